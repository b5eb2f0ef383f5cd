"""Point the Vulkan loader at Mesa's lavapipe on machines without a GPU.

SAPIEN needs a Vulkan device. On a CPU-only machine that is lavapipe, which the loader only picks reliably when
``VK_ICD_FILENAMES`` names it. This must run before SAPIEN is imported; ``sugar_envs`` calls it on import.
A user's own ``VK_ICD_FILENAMES`` (or an NVIDIA driver) always wins.
"""

from __future__ import annotations

import glob
import os

ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d")


def has_nvidia_device() -> bool:
    return os.path.exists("/dev/nvidiactl") or bool(glob.glob("/dev/nvidia[0-9]*"))


def lavapipe_icd() -> str | None:
    for directory in ICD_DIRS:
        found = sorted(glob.glob(os.path.join(directory, "lvp_icd*.json")))
        if found:
            return found[0]
    return None


def configure_vulkan_for_cpu() -> str | None:
    """Set ``VK_ICD_FILENAMES`` to lavapipe when no GPU and no user choice exist; returns what was set."""
    if os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES") or has_nvidia_device():
        return None
    icd = lavapipe_icd()
    if icd is not None:
        os.environ["VK_ICD_FILENAMES"] = icd
    return icd
