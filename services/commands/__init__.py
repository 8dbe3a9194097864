"""The ``sonarmap`` command line: the parser (cli.py), what each subcommand runs, and the roles' flags."""
