"""The parameters of each stage as frozen dataclasses, built once from the validated config.

The JSON schema (``workflow/schemas/config.schema.yaml``) is the one place the defaults are
written, with the allowed values and the descriptions: each config section has a dataclass
here whose body declares its keys (name and type, no value), and :func:`from_schema` fills in
the schema's defaults when the package is imported (a key in one and not the other is an
error then). :func:`grindstack.config.specimen_params` merges the config with the sheet's
per-specimen overrides into plain dicts (what Snakemake compares to decide a rerun), and each
rule script turns its dict into one of these objects with :meth:`StageParams.from_dict` and
passes it whole (or its fields). A key the dataclass does not know, or a missing one, is an
error there. The registration's manual corrections file (:func:`read_corrections`) is read
here too: planning reads its drops (a volume slab's masks) without the registration module.

Modules: :mod:`grindstack.params.schema` (the schema and :func:`from_schema`),
:mod:`grindstack.params.sections` (the dataclasses, the render presets),
:mod:`grindstack.params.corrections`, :mod:`grindstack.params.dissection` (the sheet's
dissections checked against the stack: a slice range and a box).

This package is at the bottom of grindstack: it imports nothing from it but ``io``, whose largest
image read (``discovery.max_image_mpx``) it sets to the schema's default when imported.
"""

from grindstack.io import set_max_image_mpx
from grindstack.params.corrections import Correction, read_corrections
from grindstack.params.dissection import check_dissection
from grindstack.params.schema import (
    CONFIG_SCHEMA,
    StageParams,
    config_schema,
    from_schema,
    schema_defaults,
    section_schema,
)
from grindstack.params.sections import (
    PRESETS,
    AssemblyParams,
    DiscoveryParams,
    DissectionParams,
    MeshParams,
    QcParams,
    RegisterParams,
    RenderParams,
    RetouchParams,
    ScaleParams,
    SegmentParams,
    SimulateParams,
    SuggestParams,
    ThresholdParams,
    TomographyParams,
    VideoParams,
    ViewerParams,
    VolumeParams,
    XrayParams,
    resolve_preset,
)

__all__ = ["CONFIG_SCHEMA", "PRESETS", "AssemblyParams", "Correction", "DiscoveryParams", "DissectionParams",
           "MeshParams", "QcParams", "RegisterParams", "RenderParams", "RetouchParams", "ScaleParams",
           "SegmentParams", "SimulateParams", "StageParams", "SuggestParams", "ThresholdParams",
           "TomographyParams", "VideoParams", "ViewerParams", "VolumeParams", "XrayParams", "check_dissection", "config_schema",
           "from_schema", "read_corrections", "resolve_preset", "schema_defaults", "section_schema"]

# io (below this package) cannot read the schema: its largest image read starts at the
# schema's default of discovery.max_image_mpx here (the planning and each rule set the config's).
set_max_image_mpx(DiscoveryParams.max_image_mpx)
