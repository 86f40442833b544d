"""The ``mpf6d`` command line: one module per subcommand, each thin (parse, call the library, print)."""
