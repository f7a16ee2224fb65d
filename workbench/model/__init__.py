"""The data model every stage shares: tick and wrap constants, typed radio events, the site
survey, and the exceptions.

Imports the standard library and numpy only; every other package may import it.
"""
