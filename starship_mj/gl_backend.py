"""Choose a working off-screen OpenGL backend (EGL, then OSMesa) before MuJoCo is imported.

MuJoCo's Python bindings read ``MUJOCO_GL`` when ``mujoco`` is first imported, and PyOpenGL fixes
its platform (``PYOPENGL_PLATFORM``) when ``OpenGL`` is first imported. Neither can be changed in
a running process afterwards, so each candidate backend is tried in a short-lived subprocess; the
first that can create a context and a MuJoCo render context wins and its name is written to
``os.environ`` for this process. Nothing in this module imports ``mujoco`` or ``OpenGL``.

The renderer (``starship_mj.render``) creates its GL context straight from ``mujoco.egl`` or
``mujoco.osmesa``, so it works even when ``mujoco`` itself was imported earlier (for example by
the replay in the same process) as long as PyOpenGL has not been imported with another platform.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence

from starship_mj.errors import RenderBackendError

BACKENDS: tuple[str, ...] = ("egl", "osmesa")
"""Backends tried, in order of preference."""

FIX_HINT: dict[str, str] = {
    "egl": "install the Debian packages libegl1 and libegl-mesa0 (or an NVIDIA driver with EGL)",
    "osmesa": "install the Debian package libosmesa6",
}
"""What to install when a backend is missing."""

PROBE_TIMEOUT_S = 60.0
"""Seconds one probe subprocess may take (llvmpipe start-up is well under 5 s)."""

# Creates a tiny context and a MuJoCo render context, renders nothing, prints OK.
_PROBE_SCRIPT = """
import ctypes.util
import sys
backend = sys.argv[1]
lib = {"egl": "EGL", "osmesa": "OSMesa"}.get(backend)
if lib is not None and ctypes.util.find_library(lib) is None:
    raise SystemExit("lib" + lib + ".so not found")
if backend == "egl":
    from mujoco.egl import GLContext
elif backend == "osmesa":
    from mujoco.osmesa import GLContext
else:
    raise SystemExit("unknown backend " + repr(backend))
import mujoco
ctx = GLContext(32, 32)
ctx.make_current()
model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
con.free()
ctx.free()
print("OK")
"""

_chosen: str | None = None


def _last_line(text: str) -> str:
    """Return the last non-empty line of ``text`` (the exception message of a traceback)."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else "no error output"


def probe_backend(name: str, *, timeout_s: float = PROBE_TIMEOUT_S) -> str | None:
    """Try one backend in a subprocess.

    Parameters
    ----------
    name : str
        ``"egl"`` or ``"osmesa"`` (anything else fails, which tests use).
    timeout_s : float
        Wall-clock limit of the probe, seconds.

    Returns
    -------
    str or None
        ``None`` when the backend works, else a one-line reason.
    """
    env = dict(os.environ, MUJOCO_GL=name, PYOPENGL_PLATFORM=name)
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE_SCRIPT, name],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return f"probe timed out after {timeout_s:.0f} s"
    except OSError as exc:
        return f"could not start the probe: {exc}"
    if proc.returncode == 0 and proc.stdout.strip().endswith("OK"):
        return None
    return _last_line(proc.stderr or proc.stdout)


def _pyopengl_platform_locked() -> str | None:
    """Return the PyOpenGL platform if ``OpenGL`` is already imported here, else ``None``."""
    if "OpenGL" not in sys.modules:
        return None
    return os.environ.get("PYOPENGL_PLATFORM", "").lower() or "default"


def select_backend(force: str | None = None, *, candidates: Sequence[str] = BACKENDS) -> str:
    """Find a working off-screen GL backend and configure this process for it.

    Call before ``mujoco``/``OpenGL`` rendering modules are used (``render_flight`` does).
    The first successful result is cached for the process.

    Parameters
    ----------
    force : str, optional
        ``"egl"`` or ``"osmesa"``: try only this backend.
    candidates : sequence of str
        Backends to try in order when ``force`` is not given.

    Returns
    -------
    str
        The backend name; ``os.environ["MUJOCO_GL"]`` and ``["PYOPENGL_PLATFORM"]`` are set to it.

    Raises
    ------
    RenderBackendError
        None works. The one-line message lists each backend tried, why it failed and which
        package would fix it.
    """
    global _chosen
    if force is not None:
        force = force.lower().strip()
    if _chosen is not None and (force is None or force == _chosen):
        return _chosen
    tried = [force] if force else list(candidates)
    locked = _pyopengl_platform_locked()
    failures: list[str] = []
    for name in tried:
        if locked is not None and locked != name:
            reason: str | None = (
                f"PyOpenGL was already imported in this process with platform {locked!r}"
            )
        else:
            reason = probe_backend(name)
        if reason is None:
            os.environ["MUJOCO_GL"] = name
            os.environ["PYOPENGL_PLATFORM"] = name
            _chosen = name
            return name
        hint = FIX_HINT.get(name, "not a known backend (use egl or osmesa)")
        failures.append(f"{name}: {reason} ({hint})")
    raise RenderBackendError("no working off-screen OpenGL backend; tried " + "; ".join(failures))


def reset_cache() -> None:
    """Forget the cached choice (tests use this)."""
    global _chosen
    _chosen = None
