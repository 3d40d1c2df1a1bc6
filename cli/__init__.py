"""The softarm command line: thin typed commands over library calls."""
