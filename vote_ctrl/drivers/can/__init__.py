"""CAN arm protocols: pure frame codecs (``frames``, ``damiao``, ``piper``); no bus I/O here."""
