"""The standard humanoids, read from the packages that ship them (never copied here).

=========================  =====================================================  ========
name                       file                                                   package
=========================  =====================================================  ========
``gymnasium_humanoid``     ``gymnasium/envs/mujoco/assets/humanoid.xml``          gymnasium
``dm_control_humanoid``    ``dm_control/suite/humanoid.xml``                      dm_control
``dm_control_cmu``         ``dm_control/suite/humanoid_CMU.xml``                  dm_control
=========================  =====================================================  ========

The first two build each shoulder from two hinges on oblique axes, the CMU humanoid from
three (z, y, x); ``joints="shoulders"`` finds them
(:func:`jointlimit.runtime.composite.find_shoulders`). ``pip install jointlimit[test]``
installs both packages.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from ..errors import Error, ExperimentError

__all__ = ["HUMANOIDS", "ModelNotInstalled", "humanoid_path", "installed_humanoids"]

#: name -> (package, path inside it)
HUMANOIDS: dict[str, tuple[str, str]] = {
    "gymnasium_humanoid": ("gymnasium", "envs/mujoco/assets/humanoid.xml"),
    "dm_control_humanoid": ("dm_control", "suite/humanoid.xml"),
    "dm_control_cmu": ("dm_control", "suite/humanoid_CMU.xml"),
}


class ModelNotInstalled(Error, FileNotFoundError):
    """A named model's package is not installed (or no longer ships the file)."""


def humanoid_path(name: str) -> Path:
    """The MJCF file of a humanoid in :data:`HUMANOIDS`.

    Raises:
        ValueError: an unknown name (the message lists the names).
        ModelNotInstalled: its package is missing or lacks the file.
    """
    if name not in HUMANOIDS:
        raise ExperimentError(f"unknown humanoid {name!r}; choose from {', '.join(HUMANOIDS)}")
    package, inner = HUMANOIDS[name]
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise ModelNotInstalled(
            f"{name} ships with the {package} package, which is not installed "
            f"(pip install {package}, or pip install 'jointlimit[test]')"
        )
    path = Path(list(spec.submodule_search_locations)[0]) / inner
    if not path.is_file():
        raise ModelNotInstalled(f"{name}: {package} is installed but has no {inner}")
    return path


def installed_humanoids() -> dict[str, Path]:
    """name -> path of every humanoid whose package is installed."""
    out = {}
    for name in HUMANOIDS:
        try:
            out[name] = humanoid_path(name)
        except ModelNotInstalled:
            continue
    return out
