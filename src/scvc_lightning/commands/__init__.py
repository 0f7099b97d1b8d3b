"""The ``scvc`` tool commands: each ``commands/<verb>.py`` parses, prints and sets the exit code (``main(argv)``)."""
