"""The `qbjax` command line (host side: may import pandas and matplotlib)."""
