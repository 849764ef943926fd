"""The build backend of bandprec: setuptools', with the build's libpinocchio following the installed pin.

The compiled kernels link ``libpinocchio_default``, whose C++ ABI changes with every release, so they must be
compiled against the Pinocchio they will run with. An isolated build (pip's default) installs its own build
requirements; this backend asks for the libpinocchio of the pin already installed in the target environment
(``libpinocchio==X``), or, where there is none, for the newest in the supported range; ``BANDPREC_PINOCCHIO=X``
names the version outright. setup.py then requires exactly that pin (``pin==X``), so pip keeps the two together.
"""

from __future__ import annotations

import importlib.metadata
import os
import sysconfig
from typing import Any

from setuptools import build_meta as _setuptools
from setuptools.build_meta import *  # noqa: F403 (the whole PEP 517/660 interface, the hooks below refined)

#: The Pinocchio releases the code supports (the pin wheel and its libpinocchio share their versions).
SUPPORTED = ">=4.0,<5"


def installed_pin() -> str | None:
    """The version of the pin installed in the environment being installed into (None if none)."""
    paths = sysconfig.get_paths()
    found = importlib.metadata.distributions(name="pin", path=list(dict.fromkeys([paths["purelib"], paths["platlib"]])))
    return next((d.version for d in found), None)


def pinocchio_requirement() -> str:
    """The libpinocchio the kernels are compiled against, as a build requirement."""
    named = os.environ.get("BANDPREC_PINOCCHIO", "").strip()
    version = named or installed_pin()
    return f"libpinocchio=={version}" if version else f"libpinocchio{SUPPORTED}"


def get_requires_for_build_wheel(config_settings: dict[str, Any] | None = None) -> list[str]:
    return [*_setuptools.get_requires_for_build_wheel(config_settings), pinocchio_requirement()]


def get_requires_for_build_editable(config_settings: dict[str, Any] | None = None) -> list[str]:
    return [*_setuptools.get_requires_for_build_editable(config_settings), pinocchio_requirement()]
