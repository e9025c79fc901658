"""The registry of studies: kind -> ``Study`` (in the spirit of mujoco_playground's registry).

Every module of ``mocomp.experiments.studies`` that defines ``STUDY`` is registered under
``STUDY.kind``; a config names its study with ``kind = "..."``.  ``get_study(kind)`` first tries
the module named like the kind (every shipped study lives in ``studies/<kind>.py``), so running
one study imports only its own module (a sweep does not import MuJoCo); listing the kinds, or a
kind no module is named after, imports them all.
"""
from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Mapping

from .config import ConfigError
from .study import Study

_STUDIES: dict[str, Study] = {}


def _discover() -> dict[str, Study]:
    if not _STUDIES:
        from . import studies

        for info in sorted(pkgutil.iter_modules(studies.__path__), key=lambda i: i.name):
            module = importlib.import_module(f"{studies.__name__}.{info.name}")
            study = getattr(module, "STUDY", None)
            if isinstance(study, Study):
                if study.kind in _STUDIES:
                    raise RuntimeError(f"two studies register kind {study.kind!r}")
                _STUDIES[study.kind] = study
    return _STUDIES


class _Registry(Mapping):
    """A read-only mapping kind -> Study that fills itself on first use."""

    def __getitem__(self, kind):
        return _discover()[kind]

    def __iter__(self):
        return iter(_discover())

    def __len__(self):
        return len(_discover())


STUDIES: Mapping[str, Study] = _Registry()


def kinds() -> list[str]:
    return sorted(STUDIES)


def _named_after(kind: str) -> Study | None:
    """The ``STUDY`` of ``studies/<kind>.py`` if that module exists and registers ``kind``."""
    from . import studies

    if not kind.isidentifier() or kind not in {i.name for i in pkgutil.iter_modules(studies.__path__)}:
        return None
    study = getattr(importlib.import_module(f"{studies.__name__}.{kind}"), "STUDY", None)
    return study if isinstance(study, Study) and study.kind == kind else None


def get_study(kind) -> Study:
    """The study registered as ``kind``; a missing or unknown kind lists the known ones."""
    if not kind:
        raise ConfigError(f"kind is missing: the config must say which study it is, "
                          f"kind = one of {kinds()}")
    if isinstance(kind, str) and not _STUDIES and (study := _named_after(kind)) is not None:
        return study
    if not isinstance(kind, str) or kind not in STUDIES:
        raise ConfigError(f"kind = {kind!r} is not a known study; known kinds {kinds()}")
    return STUDIES[kind]
