"""One module per task; importing this package registers every module in it."""

import importlib
import pkgutil

TASK_MODULES = tuple(sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_")))

for _name in TASK_MODULES:
    importlib.import_module(f"{__name__}.{_name}")
