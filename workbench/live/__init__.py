"""Live output of fixes while recording: the JSON fix message, a bounded drop-oldest outbox
per sink, the MQTT sink, and the ``LiveOutputs`` facade that fans one batch of fixes to
every sink (docs/recording.md, "Live output over MQTT"). An output layer beside the
viewer: the only package that imports paho; it may import the stages below it.
"""
