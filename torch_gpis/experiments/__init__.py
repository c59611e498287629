"""Command-line experiments; each module registers one ``torch-gpis`` subcommand."""
