"""benchmarks/ is development tooling that lives only in the source tree, never in the wheel.
The tests that check it (the RTK and ASTRA peers, the quad-kernel variants) import it from the
tree by path, so that the tree itself is never put ahead of the installed cbct on sys.path."""

import importlib.util
import os
import sys

_BENCHMARKS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")

if "benchmarks" not in sys.modules and os.path.isfile(os.path.join(_BENCHMARKS, "__init__.py")):
    _spec = importlib.util.spec_from_file_location("benchmarks", os.path.join(_BENCHMARKS, "__init__.py"),
                                                   submodule_search_locations=[_BENCHMARKS])
    _module = importlib.util.module_from_spec(_spec)
    sys.modules["benchmarks"] = _module
    _spec.loader.exec_module(_module)
