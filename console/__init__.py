"""The operator console and the command line."""
