"""``python -m sitl_stub``: the ``sitl-stub`` console entry point (``sitl_stub.cli.main``)."""

from sitl_stub.cli import main

main()
