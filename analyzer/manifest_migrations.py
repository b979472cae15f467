"""Migrations of ``manifest.json``: each version shipped before the current one, and the
shapes version 2 took as keys were added to it, brought to the current shape as plain
JSON (:func:`migrate`); :func:`analyzer.manifest_schema.load_manifest` then validates it.

Version 1 (2026-12-13) was car-following's alone; it is migrated with that scenario's
feature specs given here as data (a frozen format: the analyzer imports no scenario's
code). Within version 2, the first manifests (2026-12-15) held the exact method's
description in ``shap.method``.
"""

from __future__ import annotations

from collections.abc import Callable

from infra.jsontypes import JsonMapping, JsonObject, as_object, as_str, as_str_list

JsonDict = JsonObject

SCHEMA_VERSION = "2"
"""The version the migrations lead to (:data:`analyzer.manifest_schema.SCHEMA_VERSION`)."""

_METHODS = ("exact", "sampled", "groups")

_SPEED: JsonDict = {"unit": "m/s", "low": -40.0, "high": 40.0}
V1_FEATURE_SPECS: tuple[JsonDict, ...] = (
    {
        "name": "d",
        "unit": "m",
        "low": 0.0,
        "high": 100.0,
        "description": "bumper-to-bumper gap to the leader in the ego's lane (the sensor "
        "range when none is seen; negative only in a collision)",
        "group": "leader",
    },
    {
        **_SPEED,
        "name": "ego_vx",
        "description": "the ego's velocity along the lane",
        "group": "ego",
    },
    {
        **_SPEED,
        "name": "ego_vy",
        "description": "the ego's velocity across the lane",
        "group": "ego",
    },
    {
        **_SPEED,
        "name": "front_vx",
        "description": "the leader's velocity along the lane",
        "group": "leader",
    },
    {
        **_SPEED,
        "name": "front_vy",
        "description": "the leader's velocity across the lane",
        "group": "leader",
    },
)
"""car-following-v0's five features as version 1 recorded them (a frozen format: the
sensor range 100 m, highway-env's speed limit 40 m/s), for :func:`migrate_v1`."""

V1_EXAMPLE: dict[str, float] = {
    "d": 11.56,
    "ego_vx": 20.0,
    "ego_vy": 0.0,
    "front_vx": 21.17,
    "front_vy": 0.0,
}
"""The state version 1 showed in its examples: the paper's instance (Fig. 6), with the
lateral speeds car-following keeps at 0 m/s."""


def migrate_v1(raw: JsonMapping) -> JsonDict:
    """Version 1 (2026-12-13): car-following only, so no ``env_id``, ``feature_specs`` or
    ``example_state``; ``shap.method`` held the method's description. Version 2 names the
    scenario and its features' units and ranges (:data:`V1_FEATURE_SPECS`). The day's first
    writer listed ``files`` instead of their hashes and no ``model_sha256``: both are
    empty then (:meth:`analyzer.artefacts.AnalysisFolder.verify` refuses such a folder)."""
    out = dict(raw)
    if "files" in out:  # the first writer listed the files, without their hashes
        out.pop("files")
        out.setdefault("artefacts", {})
        out.setdefault("model_sha256", "")
    known = {as_str(f["name"], "feature spec"): dict(f) for f in V1_FEATURE_SPECS}
    features = as_str_list(out["features"], "features")
    out["env_id"] = "car-following-v0"
    out["feature_specs"] = [known.get(f, {"name": f}) for f in features]
    out.setdefault("example_state", {f: V1_EXAMPLE[f] for f in features if f in V1_EXAMPLE})
    out["analysis_version"] = "2"
    return upgrade_v2(out)


def upgrade_v2(raw: JsonMapping) -> JsonDict:
    """A version-2 manifest of 2026-12-15, before ``--shap`` chose a method: its
    ``shap.method`` is the exact method's description, and the keys added since
    (``requested``, ``groups``, ``exact_budget``, ``interaction_players``,
    ``interactions_table``) take the values that method had. A later one is returned as
    it is."""
    out = dict(raw)
    shap = dict(as_object(out["shap"], "shap"))
    if shap.get("method") in _METHODS:
        return out
    shap["description"] = shap.pop("method")
    shap.update(method="exact", requested="exact")
    shap.setdefault("groups", {})
    shap.setdefault("interaction_players", "features")
    shap.setdefault("exact_budget", 2**14 * 100)
    shap.setdefault("interactions_table", "interactions.parquet")
    out["shap"] = shap
    return out


MIGRATIONS: dict[str, Callable[[JsonMapping], JsonDict]] = {"1": migrate_v1}
"""One migration a version shipped before :data:`SCHEMA_VERSION`: to the next version."""


class UnknownVersion(ValueError):
    """A manifest of a version this shapdrive neither reads nor migrates."""


def migrate(raw: JsonMapping) -> JsonDict:
    """A manifest of any version shipped, migrated to :data:`SCHEMA_VERSION` (one
    migration a version, then the keys added within version 2), not yet validated."""
    version = str(raw.get("analysis_version"))
    while version != SCHEMA_VERSION:
        if version not in MIGRATIONS:
            raise UnknownVersion(
                f"manifest version {version} is unknown: this shapdrive reads versions "
                f"{sorted([*MIGRATIONS, SCHEMA_VERSION])}"
            )
        raw = MIGRATIONS[version](raw)
        version = str(raw["analysis_version"])
    return upgrade_v2(raw)
