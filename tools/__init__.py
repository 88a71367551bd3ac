"""dnctl: the command-line client and the offline commands."""
