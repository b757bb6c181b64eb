"""The tools people run against the daemon: ``wormctl`` and the demo."""
