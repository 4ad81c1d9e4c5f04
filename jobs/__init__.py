"""One module per command: read through ingest, call the packages, write the outputs, report progress."""
