"""The ``reclaimer-gateway`` command line: one module per subcommand, imported lazily."""
