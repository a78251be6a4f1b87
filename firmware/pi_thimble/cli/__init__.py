"""The ``pi-thimble`` command line: ``main`` is the dispatcher, one module per subcommand,
``common`` what they (and ``thimble-host``) share. docs/cli.md."""
