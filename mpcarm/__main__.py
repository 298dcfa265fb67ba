"""``python -m mpcarm``: the ``mpcarm`` command line (see :mod:`mpcarm.cli`)."""

from mpcarm.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
