"""The ONNX policy's metadata contract: key names and the layout check trainer and car share.

`marlcc-train export` writes these keys into the model's `metadata_props`; the car's loader reads
them with onnxruntime (`session.get_modelmeta().custom_metadata_map`) and calls `check_metadata`,
which refuses a model built for another observation layout with a message that says what differs.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

from marlcc.shared.observation import LAYOUT, ObservationLayout

INPUT_NAME = "obs"
"""The model's input, [batch, LAYOUT.size] float32 (observations encoded with LAYOUT)."""
OUTPUT_NAME = "action"
"""The model's output, [batch, 2] float32 in [-1, 1]; times ACTION_SCALE it is the virtual control."""

LAYOUT_VERSION = "marlcc.layout_version"
"""LAYOUT.version the policy was trained with."""
LAYOUT_HASH = "marlcc.layout_hash"
"""LAYOUT.hash the policy was trained with."""
SCENARIO = "marlcc.scenario"
"""Scenario name it was trained on."""
ALGORITHM = "marlcc.algorithm"
"""Algorithm (marlcc, mappo, ippo, plus ablation tags)."""
ACTION_SCALE = "marlcc.action_scale"
"""JSON list: output * action_scale = the virtual control (s'', d'') in m/s^2."""
SOURCE_COMMIT = "marlcc.source_commit"
"""git commit of the code that trained and exported it ("unknown" outside a checkout)."""

REQUIRED_KEYS = (LAYOUT_VERSION, LAYOUT_HASH, SCENARIO, ALGORITHM, ACTION_SCALE, SOURCE_COMMIT)


class PolicyMetadataError(ValueError):
    """The model's metadata is missing, malformed, or made for another observation layout."""


def check_metadata(meta: Mapping[str, str], layout: ObservationLayout = LAYOUT) -> list[float]:
    """Validate a model's metadata against `layout`; returns the action scale.

    Raises PolicyMetadataError naming the missing keys, or both layouts' version and hash.
    """
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise PolicyMetadataError(f"policy metadata lacks {missing}: not a model written by marlcc-train export")
    if meta[LAYOUT_HASH] != layout.hash or meta[LAYOUT_VERSION] != layout.version:
        raise PolicyMetadataError(
            f"policy observation layout mismatch: the model was trained with layout {meta[LAYOUT_VERSION]} "
            f"(hash {meta[LAYOUT_HASH]}), this code builds layout {layout.version} (hash {layout.hash}); "
            "retrain/re-export the policy with this code or run the code the model was made with"
        )
    try:
        scale = json.loads(meta[ACTION_SCALE])
    except json.JSONDecodeError as err:
        raise PolicyMetadataError(f"{ACTION_SCALE} is not JSON: {meta[ACTION_SCALE]!r}") from err
    if not (isinstance(scale, list) and len(scale) == 2 and all(isinstance(x, int | float) and x > 0 for x in scale)):
        raise PolicyMetadataError(
            f"{ACTION_SCALE} must be a JSON list of 2 positive numbers, got {meta[ACTION_SCALE]!r}")
    return [float(x) for x in scale]
