"""``python -m sitl_stub``: the ``sitl-stub`` console entry point (``sitl_stub.cli.main``)."""

from sitl_stub.cli import main

if __name__ == "__main__":  # not when a --workers process (multiprocessing spawn) imports it
    main()
