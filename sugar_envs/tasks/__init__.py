"""One module per task (modules starting with ``_`` hold shared parts).

Nothing is imported here: ``sugar_envs.catalog`` reads each module's ``@register_task`` from its source, and
``sugar_envs.registry`` imports a module when its task is first used.
"""

import pkgutil

TASK_MODULES = tuple(sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_")))
