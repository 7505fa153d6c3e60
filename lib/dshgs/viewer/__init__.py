"""`dshgs view`: the browser viewer (server.py)."""
