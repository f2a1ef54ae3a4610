"""Why MuJoCo could not open a GL context, in one line (for the render workers' errors):
what decides where the context comes from (MUJOCO_GL, PyOpenGL's platform, the EGL device,
the GL libraries and EGL vendors found), and an exception with its causes without a
traceback. No heavy imports: the render workers and the benchmark's parent use it."""

from __future__ import annotations

import os

GL_STAGES = ("import mujoco", "renderer", "first frames")  # where a missing GL shows


def gl_setup() -> dict:
    import ctypes.util
    import glob
    import platform

    vendors = sorted(
        os.path.basename(f)
        for d in ("/usr/share/glvnd/egl_vendor.d", "/etc/glvnd/egl_vendor.d")
        for f in glob.glob(os.path.join(d, "*.json"))
    )
    return dict(
        MUJOCO_GL=os.environ.get("MUJOCO_GL", "<unset>"),
        PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "<unset>"),
        MUJOCO_EGL_DEVICE_ID=os.environ.get("MUJOCO_EGL_DEVICE_ID"),
        platform=platform.platform(),
        libEGL=ctypes.util.find_library("EGL"),
        libOSMesa=ctypes.util.find_library("OSMesa"),
        egl_vendors=vendors,
    )


def describe(e: BaseException) -> str:
    """The exception and its causes on one line (no traceback)."""
    parts = []
    while e is not None and len(parts) < 4:
        parts.append(f"{type(e).__name__}: {str(e).strip()[:400]}")
        e = e.__cause__ or e.__context__
    return " <- ".join(parts)


def failure(who: str, stage: str, e: BaseException, gl_stages=GL_STAGES) -> str:
    """'<who>: <stage> failed: ...', naming the GL setup when the stage is one where GL shows."""
    if stage not in gl_stages:
        return f"{who}: {stage} failed: {describe(e)}"
    g = gl_setup()
    return (
        f"{who}: {stage} failed: no MuJoCo renderer with MUJOCO_GL={g['MUJOCO_GL']} "
        f"(PYOPENGL_PLATFORM={g['PYOPENGL_PLATFORM']}, MUJOCO_EGL_DEVICE_ID={g['MUJOCO_EGL_DEVICE_ID']}, "
        f"platform {g['platform']}, libEGL {g['libEGL']}, EGL vendors {g['egl_vendors']}, "
        f"libOSMesa {g['libOSMesa']}): {describe(e)}"
    )
