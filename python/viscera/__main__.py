"""``python -m viscera`` is the ``viscera`` command (see ``viscera --help``)."""

from viscera.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
