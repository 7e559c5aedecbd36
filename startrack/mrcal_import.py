"""mrcal, imported without pulling in setuptools (start-up time; issue 13).

mrcal's numpysane imports ``distutils.version``. In a virtual environment, setuptools' import hook
(``_distutils_hack``) answers that by importing all of setuptools: 0.1-0.2 s and ~14 MB at every
start-up. Python 3.11's own distutils serves numpysane alike, so it is imported first, with the
hook set aside for that one import; where the standard library has no distutils (3.12+), nothing
changes. ``from startrack.mrcal_import import mrcal`` in place of ``import mrcal``.
"""

from __future__ import annotations

import sys
import warnings


def _stdlib_distutils_first() -> None:
    """Import the standard library's ``distutils.version`` unless distutils is loaded or the hook absent."""
    hook = next((f for f in sys.meta_path if type(f).__module__ == "_distutils_hack"), None)
    if hook is None or "distutils" in sys.modules:
        return
    at = sys.meta_path.index(hook)
    sys.meta_path.remove(hook)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            import distutils.version  # noqa: F401
    except ImportError:
        pass
    finally:
        sys.meta_path.insert(at, hook)


_stdlib_distutils_first()

try:
    import mrcal
except ImportError as exc:  # pragma: no cover - install problem
    raise ImportError("startrack needs mrcal: run scripts/setup.sh (Debian: apt-get install python3-mrcal)") from exc

__all__ = ["mrcal"]
