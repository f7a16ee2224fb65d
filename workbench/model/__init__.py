"""The data model every stage shares: tick and wrap constants, typed radio events, the site
survey, the exceptions, and the contract of a live output sink.

Imports the standard library and numpy only (pandas names a type, never imported at run
time); every other package may import it.
"""
