"""The ``vpil`` command line (installed as the package ``vpil_cli``)."""
