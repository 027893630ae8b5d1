"""The command line: the pdnscd command, one module per subcommand, and the scene-reference generator."""
