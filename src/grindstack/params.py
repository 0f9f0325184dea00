"""The parameters of each stage as frozen dataclasses, built once from the validated config.

The JSON schema (``workflow/schemas/config.schema.yaml``) is the one source of the defaults and
of the allowed values; :func:`grindstack.config.specimen_params` merges the config with the
sheet's per-specimen overrides into plain dicts (what Snakemake compares to decide a rerun), and
each stage turns its dict into one of these objects with :meth:`StageParams.from_dict` and
passes it whole. A key the dataclass does not know, or a missing one, is an error there, so the
schema and the code cannot drift apart silently.

This module is at the bottom of the package: it imports nothing from grindstack but ``io``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Self

from grindstack.io import InputError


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
