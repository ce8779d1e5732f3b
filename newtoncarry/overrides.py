"""Changing frozen configs by dotted path: ``override(cfg, "model.sim.mujoco.iterations", "10")``.

The command lines' ``--set`` / ``--ppo-set`` (read by :func:`parse_overrides`), the scenarios'
``overrides`` and the saved ``scenario.json`` / ``policy.json`` files all go through
:func:`apply_overrides`. Keys of fields
that moved into a section keep working through :data:`MOVED`, so files saved before a move load.
"""

from __future__ import annotations

import dataclasses

from newtoncarry.config import SimConfig

MOVED: dict[type, dict[str, str]] = {
    SimConfig: {
        "iterations": "mujoco.iterations",
        "ls_iterations": "mujoco.ls_iterations",
        "solver": "mujoco.solver",
        "integrator": "mujoco.integrator",
        "cone": "mujoco.cone",
        "impratio": "mujoco.impratio",
        "tolerance": "mujoco.tolerance",
        "ls_tolerance": "mujoco.ls_tolerance",
        "warmstart": "mujoco.warmstart",
        "hinge_solref": "mujoco.hinge_solref",
        "hinge_solimp": "mujoco.hinge_solimp",
        "njmax_per_robot": "contacts.njmax_per_robot",
        "njmax_base": "contacts.njmax_base",
        "nconmax_per_robot": "contacts.nconmax_per_robot",
        "nconmax_base": "contacts.nconmax_base",
        "contact_gap": "contacts.contact_gap",
        "terrain_collider": "contacts.terrain_collider",
        "terrain_contacts_per_robot": "contacts.terrain_contacts_per_robot",
        "terrain_contacts_base": "contacts.terrain_contacts_base",
        "proxy_spacing": "contacts.proxy_spacing",
        "use_graph": "capture.use_graph",
        "graph_mode": "capture.graph_mode",
    },
}
"""Old keys of moved fields, per section type: ``{section type: {old path: new path}}``, both
relative to the section. ``SimConfig`` held all 26 fields before its split into ``mujoco``,
``contacts`` and ``capture``: ``model.sim.warmstart`` is ``model.sim.mujoco.warmstart`` now
(``dt``, ``substeps``, ``settle_time`` and ``device`` stayed)."""


def replace(cfg, **changes):
    """``dataclasses.replace`` re-exported so scenarios read naturally."""
    return dataclasses.replace(cfg, **changes)


def _current_path(cfg, path: str) -> str:
    """``path`` (relative to ``cfg``) with an old key of a moved field turned into its new one."""
    return MOVED.get(type(cfg), {}).get(path, path)


def lookup(cfg, path: str):
    """The value at dotted ``path`` of ``cfg``, old keys (:data:`MOVED`) included."""
    path = _current_path(cfg, path)
    head, _, rest = path.partition(".")
    value = getattr(cfg, head)
    return lookup(value, rest) if rest else value


def override(cfg, path: str, value):
    """``cfg`` with the field at dotted ``path`` (``"rewards.tracking_sigma"``,
    ``"model.sim.mujoco.iterations"``) set to ``value``. Strings, as typed on a command line,
    are converted to the type of the current value; unknown names raise ``ValueError``
    listing the valid ones."""
    path = _current_path(cfg, path)
    head, _, rest = path.partition(".")
    names = [f.name for f in dataclasses.fields(cfg)]
    if head not in names:
        raise ValueError(f"{type(cfg).__name__} has no field {head!r} (in {path!r}); fields: {', '.join(names)}")
    current = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ValueError(f"{head!r} is a value, not a section, in {path!r}")
        return dataclasses.replace(cfg, **{head: override(current, rest, value)})
    if dataclasses.is_dataclass(current):
        fields = ", ".join(f.name for f in dataclasses.fields(current))
        raise ValueError(f"{path!r} is a section; set one of its fields: {fields}")
    field = next(f for f in dataclasses.fields(cfg) if f.name == head)
    optional = any(word in str(field.type) for word in ("None", "Optional"))
    if optional and isinstance(value, str) and value.strip().lower() == "none":
        return dataclasses.replace(cfg, **{head: None})
    return dataclasses.replace(cfg, **{head: _coerce(value, current, path)})


def _coerce(value, current, path: str):
    if not isinstance(value, str) or isinstance(current, str):
        return value
    try:
        if isinstance(current, bool):
            lowered = value.strip().lower()
            if lowered not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                raise ValueError(value)
            return lowered in ("true", "1", "yes", "on")
        if isinstance(current, int):
            return int(value)
        if isinstance(current, float):
            return float(value)
        if isinstance(current, tuple):
            kind = type(current[0]) if current else float
            return tuple(kind(v) for v in value.strip("()[] ").split(",") if v.strip())
        if current is None:  # optional fields (e.g. the device): numbers stay numbers
            for kind in (int, float):
                try:
                    return kind(value)
                except ValueError:
                    pass
            return value
    except ValueError:
        raise ValueError(f"cannot set {path!r} to {value!r}: expected {type(current).__name__}") from None
    raise ValueError(f"cannot set {path!r} from a string (its value is a {type(current).__name__})")


def apply_overrides(cfg, overrides: dict):
    """Apply ``{dotted path: value}`` in order (see :func:`override`)."""
    for path, value in overrides.items():
        cfg = override(cfg, path, value)
    return cfg


def parse_overrides(items: list[str], flag: str = "--set") -> dict[str, str]:
    """``["path=value", ...]`` from ``--set`` / ``--ppo-set`` as ``{path: value}``; a malformed
    item is one ``SystemExit`` line naming ``flag``."""
    out = {}
    for item in items:
        path, sep, value = item.partition("=")
        if not sep or not path.strip():
            raise SystemExit(f"{flag} takes PATH=VALUE, got {item!r}")
        out[path.strip()] = value.strip()
    return out
