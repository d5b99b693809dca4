"""Loading a script of bench/ (not a package) as a module, for the tests of its functions."""

import importlib.util
import sys
from types import ModuleType

from tests.support import REPO


def load_bench_script(name: str) -> ModuleType:
    """bench/<name>.py, executed as a fresh module named `name`."""
    if str(REPO / "bench") not in sys.path:  # the scripts import their shared `common` module
        sys.path.append(str(REPO / "bench"))
    spec = importlib.util.spec_from_file_location(name, REPO / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class is made
    spec.loader.exec_module(module)
    return module
