"""The Jupyter kernel every notebook runs on: register it, and quiet its start-up warnings."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

__all__ = ["KERNEL_NAME", "KERNEL_DISPLAY_NAME", "ensure_kernel", "kernel_extra_arguments"]

#: The Jupyter kernel every notebook runs on: the project's venv.
KERNEL_NAME = "robustemg"
KERNEL_DISPLAY_NAME = "Python (robustemg)"


def ensure_kernel(name: str = KERNEL_NAME) -> str:
    """Make sure Jupyter knows kernel ``name``; register this interpreter's if not.

    The kernel is installed with ``python -m ipykernel install --sys-prefix``
    from the running interpreter (the project's venv), which is what ``make
    install`` does. A registered kernel whose interpreter no longer exists is
    re-registered.

    Returns
    -------
    str
        The kernel spec's folder.
    """
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    manager = KernelSpecManager()
    try:
        spec = manager.get_kernel_spec(name)
        exe = Path(spec.argv[0]) if spec.argv else None
        if exe is None or not exe.is_absolute() or exe.exists():
            return spec.resource_dir
    except NoSuchKernel:
        pass
    command = [
        sys.executable, "-m", "ipykernel", "install", "--sys-prefix",
        "--name", name, "--display-name", KERNEL_DISPLAY_NAME if name == KERNEL_NAME else name,
    ]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(
            f"kernel {name!r} is not registered and `{' '.join(command)}` failed: {done.stderr.strip()}"
        )
    return KernelSpecManager().get_kernel_spec(name).resource_dir



def kernel_extra_arguments(kernel_name: str) -> list[str]:
    """Silence an IPython kernel's own warnings (one TCP-encryption warning per start).

    Twelve identical warnings per grid would bury the outcome table; errors
    still show. Other kernels get no extra arguments.
    """
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        argv = KernelSpecManager().get_kernel_spec(kernel_name).argv
    except NoSuchKernel:
        return []
    return ["--IPKernelApp.log_level=ERROR"] if any("ipykernel" in a for a in argv) else []

