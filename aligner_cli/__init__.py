"""The `aligner` command line. Thin: parse arguments, call the engine or the services, print."""
