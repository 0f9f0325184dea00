"""The config schema as the source of the parameter dataclasses' defaults.

:func:`from_schema` turns a class body of annotated names into the frozen dataclass of one
config section, its defaults read from ``workflow/schemas/config.schema.yaml`` (the one place
they are written); :class:`StageParams` is the base of those classes.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from pathlib import Path
from typing import Any, ClassVar, Self

import yaml

from grindstack.io import InputError

__all__ = ["CONFIG_SCHEMA", "StageParams", "config_schema", "from_schema", "schema_defaults", "section_schema"]


@dataclasses.dataclass(frozen=True)
class StageParams:
    """Base of the stage parameter classes: construction from and back to a plain dict."""

    #: the config section these parameters come from (for error messages)
    section: ClassVar[str] = ""

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Self:
        """Build the parameters from a stage's config dict.

        Parameters
        ----------
        values : dict
            The stage's section of :func:`grindstack.config.specimen_params` (schema defaults
            filled in).

        Raises
        ------
        InputError
            A key that this stage does not know, or one it needs that is missing.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise InputError(
                f"config section '{cls.section}' has unknown key(s) {', '.join(unknown)}: "
                f"remove them (known keys: {', '.join(sorted(names))})"
            )
        missing = sorted(f.name for f in dataclasses.fields(cls)
                         if f.name not in values and f.default is dataclasses.MISSING
                         and f.default_factory is dataclasses.MISSING)
        if missing:
            raise InputError(f"config section '{cls.section}' lacks key(s) {', '.join(missing)}: add them")
        return cls(**values)

    def as_dict(self) -> dict[str, Any]:
        """The parameters as a plain dict (for provenance records)."""
        return dataclasses.asdict(self)


#: The configuration's JSON schema: the one source of the defaults (and of the allowed values
#: and the descriptions) of every config section's dataclass below.
CONFIG_SCHEMA = Path(__file__).resolve().parents[3] / "workflow" / "schemas" / "config.schema.yaml"


@functools.cache
def config_schema() -> dict:
    """The config schema (:data:`CONFIG_SCHEMA`), read once.

    Raises
    ------
    InputError
        The schema file is missing (a copy of the package without its workflow folder).
    """
    if not CONFIG_SCHEMA.is_file():
        raise InputError(f"{CONFIG_SCHEMA}: the config schema is missing; the parameter defaults are read from it "
                         "(run from a checkout of grindstack, or install it editable: pip install -e .)")
    with open(CONFIG_SCHEMA, encoding="utf-8") as fh:  # libyaml's safe loader where built (every job reads it)
        return yaml.load(fh, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))


def _resolved(node: dict, root: dict) -> dict:
    ref = node.get("$ref")
    if isinstance(ref, str) and ref.startswith("#/"):
        for part in ref[2:].split("/"):
            root = root[part]
        return root
    return node


def section_schema(section: str) -> dict:
    """The schema of one config section: its dotted path, ``<*>`` for an entry of an open
    mapping (``mesh``, ``simulate.<*>``, ``dissections.<*>.<*>``).

    Parameters
    ----------
    section : str
        The section's path.
    """
    root = config_schema()
    node = root
    for part in section.split("."):
        node = _resolved(node, root)
        node = node["additionalProperties"] if part == "<*>" else node["properties"][part]
    return _resolved(node, root)


def schema_defaults(section: str, *, skip_prefix: str | None = None) -> dict[str, tuple[bool, Any]]:
    """``{key: (has a value when left out, that value)}`` for every key of a section, in the
    schema's order: the schema's ``default``, None for an optional key without one (the
    stage's own rule decides, e.g. ``render.samples``: the preset's), none for a required key.

    Parameters
    ----------
    section : str
        As :func:`section_schema`.
    skip_prefix : str, optional
        Leave out the keys that start with it (``render``'s ``xray_*`` keys).
    """
    node = section_schema(section)
    required = set(node.get("required", []))
    out = {}
    for key, sub in node["properties"].items():
        if skip_prefix and key.startswith(skip_prefix):
            continue
        if "default" in sub:
            out[key] = (True, sub["default"])
        elif "default" in _resolved(sub, config_schema()):
            out[key] = (True, _resolved(sub, config_schema())["default"])
        else:
            out[key] = (key not in required, None)
    return out


def _declared(cls: type) -> list[str]:
    """The fields a class body declares (annotated names, less ``ClassVar`` ones)."""
    return [name for name, kind in cls.__dict__.get("__annotations__", {}).items()
            if not str(kind).startswith(("ClassVar", "typing.ClassVar"))]


def from_schema(section: str, *, skip_prefix: str | None = None):
    """Make a class body of annotated names (no values) the frozen, keyword-only dataclass
    of a config section, its defaults filled in from the schema (:func:`schema_defaults`).

    A key the schema has and the class lacks, or the reverse, is an error when the module is
    imported (the two cannot drift apart); a default is never written here a second time.

    Parameters
    ----------
    section : str
        As :func:`section_schema`; also the class's ``section`` (named in errors).
    skip_prefix : str, optional
        As :func:`schema_defaults`.
    """
    def wrap(cls: type) -> type:
        defaults = schema_defaults(section, skip_prefix=skip_prefix)
        declared = _declared(cls)
        if set(declared) != set(defaults):
            raise TypeError(
                f"{cls.__name__} and section {section!r} of {CONFIG_SCHEMA} differ: only in the class "
                f"{sorted(set(declared) - set(defaults))}, only in the schema {sorted(set(defaults) - set(declared))}; "
                "declare each schema key once in the class (name: type, no value)")
        for name in declared:
            has, value = defaults[name]
            if isinstance(value, (list, dict)):
                setattr(cls, name, dataclasses.field(default_factory=functools.partial(copy.deepcopy, value)))
            elif has:
                setattr(cls, name, value)
        cls.section = section
        return dataclasses.dataclass(frozen=True, kw_only=True)(cls)

    return wrap


