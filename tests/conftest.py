"""Shared pytest configuration of the mpcarm test suite.

The only job of this file is to make ``import mpcarm`` work when the tests are run from a
checkout without installing the package; once mpcarm is installed (editable or not) the
path below is the package's own location and the insertion is harmless.
"""

import pathlib
import sys

_ROOT = str(pathlib.Path(__file__).resolve().parent.parent)
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
