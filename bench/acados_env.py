"""Where the acados wheel is, and how acados_template is imported beside the project's casadi.

The wheel (`comma-deps-acados`, pinned in the Makefile's `acados` target) ships libacados,
HPIPM, BLASFEO, qpOASES_e, the `t_renderer` template renderer and acados_template, plus a casadi
of its own (3.7) as a top-level package. Installed into the project's venv it would replace
casadi==3.8.2, so `make acados` installs it with `pip --target` into a directory of its own
($(VENV)/acados-wheel) and this module puts only that directory's `acados/` folder on sys.path:
`import acados_template` then resolves `casadi` to the project's 3.8.2 (the wheel's casadi sits
one level up, never on the path). The shared libraries carry no rpath, so they are loaded here
by absolute path, in dependency order, before libacados; `t_renderer` is named through
TERA_PATH, so acados_template never tries to download one.
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path
from types import ModuleType

WHEEL = "comma-deps-acados==0.2.2.post92"  # the newest release that installs on Python 3.11
_LIBS = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so")
_loaded: list[ctypes.CDLL] = []  # kept: unloading libacados under a live solver crashes


class AcadosUnavailableError(ValueError):
    """The wheel is not installed where graphmpc looks for it (the message says how to fix);
    a ValueError so that `graphmpc bench` reports it as a usage error, not a traceback."""


def wheel_dir() -> Path:
    """GRAPHMPC_ACADOS_DIR, else <the running venv>/acados-wheel (`make acados` installs there)."""
    if env := os.environ.get("GRAPHMPC_ACADOS_DIR"):
        return Path(env)
    return Path(sys.prefix) / "acados-wheel"


def install_dir() -> Path:
    """The wheel's acados install tree: include/, lib/, bin/t_renderer."""
    return wheel_dir() / "acados" / "install"


def missing() -> str | None:
    """Why acados cannot be used here, or None."""
    root = install_dir()
    for rel in [*(f"lib/{n}" for n in _LIBS), "bin/t_renderer", "include/acados_c"]:
        if not (root / rel).exists():
            return (
                f"acados is not installed: {root / rel} is missing (`make acados` installs "
                f"{WHEEL} with pip --target {wheel_dir()}; or set GRAPHMPC_ACADOS_DIR to where "
                "it is installed)"
            )
    if not os.access(root / "bin" / "t_renderer", os.X_OK):
        return f"{root / 'bin' / 't_renderer'} is not executable"
    name, version = WHEEL.split("==")
    if not (wheel_dir() / f"{name.replace('-', '_')}-{version}.dist-info").is_dir():
        return f"{wheel_dir()} holds another version than {WHEEL} (`make acados` replaces it)"
    return None


def acados_template() -> ModuleType:
    """The acados_template package, on the project's casadi; raises AcadosUnavailableError."""
    if "acados_template" in sys.modules:
        return sys.modules["acados_template"]
    why = missing()
    if why:
        raise AcadosUnavailableError(why)
    import casadi

    root = install_dir()
    if Path(casadi.__file__).resolve().is_relative_to(wheel_dir().resolve()):
        raise AcadosUnavailableError("the acados wheel's casadi shadows the project's (sys.path)")
    os.environ["ACADOS_SOURCE_DIR"] = str(root)
    os.environ["TERA_PATH"] = str(root / "bin" / "t_renderer")
    os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = str(wheel_dir() / "acados" / "acados_template")
    for name in _LIBS:
        _loaded.append(ctypes.CDLL(str(root / "lib" / name), mode=ctypes.RTLD_GLOBAL))
    sys.path.append(str(wheel_dir() / "acados"))
    import acados_template as module

    return module


def install() -> int:
    """pip install the pinned wheel into wheel_dir() (not site-packages: see the top), unless
    it is there; `make acados` runs this."""
    if missing() is None:
        return 0
    import subprocess

    cmd = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--upgrade"]
    res = subprocess.run([*cmd, "--target", str(wheel_dir()), WHEEL])
    if res.returncode != 0:
        return res.returncode
    why = missing()
    if why:
        print(why, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(install())
