"""``python -m sugar_envs.render_device [--quiet]``: exit 0 if SAPIEN finds a render device, else 1.

Runs in its own process in setup, so a failed Vulkan initialisation cannot take the caller down.
"""

from __future__ import annotations

import sys

from sugar_envs.vulkan import configure_vulkan_for_cpu


def probe() -> str:
    """Create a SAPIEN render system and return a one-line description of its device; raises if none."""
    configure_vulkan_for_cpu()
    import sapien

    system = sapien.render.RenderSystem()
    device = system.device
    return f"{device.name} ({'cuda' if device.is_cuda() else 'vulkan'})"


def main(argv: list[str] | None = None) -> int:
    quiet = "--quiet" in (argv if argv is not None else sys.argv[1:])
    try:
        description = probe()
    except Exception as error:  # any failure means "no usable device"; say which
        if not quiet:
            print(f"no usable render device: {error}", file=sys.stderr)
        return 1
    if not quiet:
        print(description)
    return 0


if __name__ == "__main__":
    sys.exit(main())
