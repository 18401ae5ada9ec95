"""A recorded session's output path and parameters (``mjca filter``'s ``--config`` and
overrides): ``default_output_path``, ``load_config``, ``session_params``. ``mjca.session``
re-exports them.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Mapping

from .control import ControlParams
from .errors import InputError
from .params import PipelineParams, dataclass_from_table, load_toml_table

__all__ = ["OUTPUT_SUFFIX", "default_output_path", "load_config", "session_params"]

#: What ``mjca filter`` appends to the recording's stem for its default output.
OUTPUT_SUFFIX = ".mjca.mcap"



def default_output_path(recording: str | os.PathLike) -> Path:
    """The output beside the recording: ``session.mcap`` -> ``session.mjca.mcap``; a rosbag2
    folder ``session/`` (or its ``metadata.yaml``) -> ``session.mjca.mcap`` beside the folder."""
    path = Path(os.fspath(recording)).expanduser().absolute()
    if path.name == "metadata.yaml" and path.is_file():
        path = path.parent
    if path.is_dir():
        return path.parent / f"{path.name}{OUTPUT_SUFFIX}"
    stem = path.name[: -len(".mcap")] if path.name.endswith(".mcap") else path.stem
    return path.with_name(f"{stem}{OUTPUT_SUFFIX}")


def load_config(path: str | os.PathLike) -> tuple[dict[str, Any], dict[str, Any]]:
    """(pipeline table, control table) of a TOML configuration file.

    The file holds ``[pipeline]`` (``PipelineParams`` names) and/or ``[control]``
    (``ControlParams`` names) tables, or flat ``name = value`` lines, each name going to the
    dataclass that has it (``rho``, which both have, to both). Unknown names are an
    ``InputError`` naming the file and the name.
    """
    table = load_toml_table(path)
    where = str(path)
    if "pipeline" in table or "control" in table:
        others = sorted(k for k in table if k not in ("pipeline", "control"))
        if others:
            raise InputError(f"{where}: unknown keys beside [pipeline] and [control]: {', '.join(others)}")
        pipeline, control = table.get("pipeline", {}), table.get("control", {})
        for name, value in (("pipeline", pipeline), ("control", control)):
            if not isinstance(value, dict):
                raise InputError(f"{where}: {name} must be a table ([{name}])")
        return dict(pipeline), dict(control)
    pipeline_names = {f.name for f in dataclasses.fields(PipelineParams)}
    control_names = {f.name for f in dataclasses.fields(ControlParams)}
    unknown = sorted(set(table) - pipeline_names - control_names)
    if unknown:
        raise InputError(
            f"{where}: unknown parameter(s) {', '.join(unknown)} (not a PipelineParams or ControlParams name)"
        )
    pipeline = {k: v for k, v in table.items() if k in pipeline_names}
    control = {k: v for k, v in table.items() if k in control_names}
    return pipeline, control


def session_params(
    config: str | os.PathLike | None = None,
    pipeline: Mapping[str, Any] | None = None,
    control: Mapping[str, Any] | None = None,
) -> tuple[PipelineParams, ControlParams]:
    """The parameters of a session: defaults, then the ``config`` file, then the overrides
    (``None`` values are ignored), each level winning over the one before.

    The controller's ``rho`` is the pipeline's (SPEC 7) unless the config's control part or
    the control overrides give one; a ``rho`` pipeline override sets both.
    """
    pipe_table, control_table = load_config(config) if config is not None else ({}, {})
    where = str(config) if config is not None else "parameters"
    overrides = {k: v for k, v in (pipeline or {}).items() if v is not None}
    pipe_table.update(overrides)
    control_table.update({k: v for k, v in (control or {}).items() if v is not None})
    params = dataclass_from_table(PipelineParams, pipe_table, where)
    if "rho" in overrides:
        control_table["rho"] = params.rho
    control_table.setdefault("rho", params.rho)
    control_params = dataclass_from_table(ControlParams, control_table, where)
    return params, control_params
