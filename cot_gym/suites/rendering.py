"""Headless OpenGL for MuJoCo's offscreen renders: find a backend that works here, or say why not.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when a render context is first made. Left
unset, Gymnasium tries glfw, then EGL, then OSMesa inside one process; on a machine without a
display the failed tries leave PyOpenGL bound to the wrong platform, so every later try fails
too. Instead, before any OpenGL is loaded, :func:`offscreen_backend` asks the system libraries
directly (through ``ctypes``, which leaves PyOpenGL untouched) whether EGL, then OSMesa, can make a
context, and sets ``MUJOCO_GL`` to the first that can. A ``MUJOCO_GL`` the user set is kept; when
it names EGL or OSMesa and that library cannot be loaded, the error says so before MuJoCo fails
deep inside PyOpenGL.

>>> from cot_gym.suites.rendering import choose_backend
>>> choose_backend(None, probes={"egl": lambda: False, "osmesa": lambda: True})
'osmesa'
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import traceback
from collections.abc import Callable, Mapping
from typing import Any

#: Offscreen backends tried, in order, when ``MUJOCO_GL`` is unset.
HEADLESS_BACKENDS = ("egl", "osmesa")

INSTALL_HINT = (
    "MuJoCo pixel observations and videos need headless OpenGL: install Mesa's EGL "
    "(Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri) or OSMesa (apt-get install "
    "libosmesa6), or set MUJOCO_GL to a backend that works on this machine"
)


class RenderingUnavailableError(RuntimeError):
    """No OpenGL backend MuJoCo can render with offscreen on this machine."""


def _load(*names: str | None) -> ctypes.CDLL | None:
    for name in names:
        if name is None:
            continue
        try:
            return ctypes.CDLL(name)
        except OSError:
            continue
    return None


def egl_works() -> bool:
    """Whether EGL can initialise a device display, as ``mujoco.egl`` will ask it to."""
    egl = _load("libEGL.so.1", ctypes.util.find_library("EGL"))
    if egl is None:
        return False
    egl.eglGetProcAddress.restype = ctypes.c_void_p
    egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    query_address = egl.eglGetProcAddress(b"eglQueryDevicesEXT")
    display_address = egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
    if not query_address or not display_address:
        return False
    query_devices = ctypes.CFUNCTYPE(
        ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
    )(query_address)
    platform_display = ctypes.CFUNCTYPE(
        ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p
    )(display_address)
    egl.eglInitialize.restype = ctypes.c_uint
    egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    devices, count = (ctypes.c_void_p * 16)(), ctypes.c_int(0)
    if not query_devices(len(devices), devices, ctypes.byref(count)):
        return False
    platform_device = 0x313F  # EGL_PLATFORM_DEVICE_EXT
    for device in devices[: count.value]:
        display = platform_display(platform_device, device, None)
        # Left initialised: a device's display is one per process, so terminating it here would
        # also end the display of a MuJoCo context already rendering; initialising twice is a no-op.
        if display and egl.eglInitialize(display, None, None):
            return True
    return False


def osmesa_works() -> bool:
    """Whether OSMesa can create (and destroy) a context of the kind ``mujoco.osmesa`` makes."""
    osmesa = _load("libOSMesa.so.8", "libOSMesa.so.6", ctypes.util.find_library("OSMesa"))
    if osmesa is None or not hasattr(osmesa, "OSMesaCreateContextExt"):
        return False
    osmesa.OSMesaCreateContextExt.restype = ctypes.c_void_p
    osmesa.OSMesaCreateContextExt.argtypes = (
        [ctypes.c_uint] + [ctypes.c_int] * 3 + [ctypes.c_void_p]
    )
    osmesa.OSMesaDestroyContext.argtypes = [ctypes.c_void_p]
    context = osmesa.OSMesaCreateContextExt(0x1908, 24, 8, 0, None)  # OSMESA_RGBA
    if not context:
        return False
    osmesa.OSMesaDestroyContext(context)
    return True


#: How each headless backend is probed; tests pass their own to control what the probe sees.
PROBES: Mapping[str, Callable[[], bool]] = {"egl": egl_works, "osmesa": osmesa_works}


def choose_backend(
    setting: str | None, probes: Mapping[str, Callable[[], bool]] | None = None
) -> str:
    """The ``MUJOCO_GL`` value to render with, given the user's ``setting`` (None: unset).

    ``probes`` maps each headless backend to a check that it works (default :data:`PROBES`).

    Raises:
        RenderingUnavailableError: ``setting`` names a headless backend whose library does not
            work here, or ``setting`` is unset and neither EGL nor OSMesa works.
    """
    probes = PROBES if probes is None else probes
    if setting is not None and setting.strip():
        backend = setting.strip().lower()
        if backend in probes and not probes[backend]():
            raise RenderingUnavailableError(
                f"MUJOCO_GL={setting!r}, but {backend} cannot create an OpenGL context on this "
                f"machine. {INSTALL_HINT}"
            )
        return backend
    for backend in HEADLESS_BACKENDS:
        if probes[backend]():
            return backend
    raise RenderingUnavailableError(f"neither EGL nor OSMesa works here. {INSTALL_HINT}")


def offscreen_backend() -> str:
    """Select this process's MuJoCo OpenGL backend (once) and export it as ``MUJOCO_GL``.

    Call before the first MuJoCo render; the suites' env factories do so whenever they create
    an env that renders. Child processes (vectorised envs) inherit the choice and do not probe.

    Raises:
        RenderingUnavailableError: as :func:`choose_backend`; the message names what to install.
    """
    global _selected
    if _selected is None:
        _selected = choose_backend(os.environ.get("MUJOCO_GL"))
        os.environ["MUJOCO_GL"] = _selected
    return _selected


_selected: str | None = None


def render_frame(env: Any) -> Any:
    """``env.render()``, leaving nothing half-built behind when the OpenGL context fails.

    A failed first render leaves MuJoCo/Gymnasium render contexts half-constructed, referenced
    by the exception's frames, whose finalizers raise. Collected later by the garbage collector,
    at whatever moment it runs, they report through ``sys.unraisablehook``; when that moment is
    inside another ``ast.parse`` (pytest formatting a failure does this), CPython 3.11 raises
    ``SystemError: AST constructor recursion depth mismatch`` and takes the caller down. Here
    the frames are cleared and the objects collected at once, so their errors surface now.
    """
    try:
        return env.render()
    except Exception as error:
        traceback.clear_frames(error.__traceback__)
        gc.collect()
        raise RenderingUnavailableError(
            f"rendering with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} failed "
            f"({type(error).__name__}: {error}). {INSTALL_HINT}"
        ) from error
