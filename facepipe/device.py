"""OpenCL device selection, shared by the renderer and ``facepipe info``.

The device is chosen by ``FACEPIPE_DEVICE`` (or the ``--device`` flag, which sets it):
``"P:D"`` picks platform P, device D by index; any other string picks the first
device whose platform or device name contains it (case-insensitive). Without it,
the first GPU is preferred, then the first device of any type.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from facepipe.errors import NoOpenCLError

ENV_VAR = "FACEPIPE_DEVICE"

# PoCL's CPU driver lets its worker threads migrate; on a 2-core machine two of them often
# share one core and kernels then take twice as long, at random (measured: shade kernel
# median 4.2 ms unpinned vs 2.0 ms pinned, same minimum). Pinning them is PoCL's own switch;
# it must be set before the first OpenCL call of the process, and a user's value wins.
os.environ.setdefault("POCL_AFFINITY", "1")

INSTALL_HINT = (
    "no OpenCL platform found. Install PoCL, the portable CPU implementation: "
    "`pip install pocl-binary-distribution` inside the project's .venv (make does this), "
    "or your distribution's `pocl-opencl-icd` package; a GPU vendor's OpenCL driver works too. "
    "Check with `facepipe info`."
)


@dataclass(frozen=True)
class DeviceInfo:
    """One OpenCL device as listed by ``facepipe info``."""

    platform_index: int
    device_index: int
    platform: str
    platform_version: str
    name: str
    version: str
    kind: str
    global_mem_mib: int
    compute_units: int

    @property
    def spec(self) -> str:
        return f"{self.platform_index}:{self.device_index}"


def _platforms():
    import pyopencl as cl

    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:  # raised by the ICD loader when no platform is installed
        raise NoOpenCLError(f"{INSTALL_HINT} ({exc})") from None
    if not platforms:
        raise NoOpenCLError(INSTALL_HINT)
    return platforms


def list_devices() -> list[DeviceInfo]:
    """All OpenCL devices of all platforms, in platform/device index order."""
    import pyopencl as cl

    out = []
    for pi, plat in enumerate(_platforms()):
        try:
            devices = plat.get_devices()
        except cl.Error:
            devices = []
        for di, dev in enumerate(devices):
            out.append(
                DeviceInfo(
                    pi, di, plat.name.strip(), plat.version.strip(), dev.name.strip(),
                    dev.version.strip(), cl.device_type.to_string(dev.type),
                    dev.global_mem_size // 2**20, dev.max_compute_units,
                )
            )
    if not out:
        raise NoOpenCLError(INSTALL_HINT)
    return out


def choose_device(spec: str | None = None) -> DeviceInfo:
    """The device the pipeline uses: ``spec``, else ``$FACEPIPE_DEVICE``, else GPU first."""
    spec = spec if spec is not None else os.environ.get(ENV_VAR) or None
    devices = list_devices()
    if spec:
        if ":" in spec and all(part.isdigit() for part in spec.split(":", 1)):
            for d in devices:
                if d.spec == spec:
                    return d
        else:
            for d in devices:
                if spec.lower() in f"{d.platform} {d.name}".lower():
                    return d
        known = ", ".join(f"{d.spec} ({d.platform} / {d.name})" for d in devices)
        raise NoOpenCLError(f"{ENV_VAR}={spec!r} matches no OpenCL device; devices: {known}")
    gpus = [d for d in devices if "GPU" in d.kind]
    return (gpus or devices)[0]


def create_context(spec: str | None = None):
    """``(pyopencl.Context, pyopencl.Device, DeviceInfo)`` for the chosen device."""
    import pyopencl as cl

    info = choose_device(spec)
    device = _platforms()[info.platform_index].get_devices()[info.device_index]
    return cl.Context([device]), device, info
