"""Checkpoints: ``.pt`` resume files and safetensors model exports with a JSON card.

Two formats, both versioned (``FORMAT_VERSION``):

* **Resume** (``save_checkpoint`` / ``load_checkpoint`` / ``resume``): one ``.pt`` file holding the network's
  ``state_dict``, its constructor arguments, the learner's full ``state_dict`` and its config (a plain dict
  from ``dataclasses.asdict``), optionally an optimiser's ``state_dict``, and free-form metadata. Read with
  ``torch.load(weights_only=True)``: nothing in it is an arbitrary pickled object.
* **Export** (``export_model`` / ``load_model``): ``NAME.safetensors`` (the network's tensors: ``centers``
  (u, r), ``widths`` (u, r), ``weight`` (u, p, s), ``input_offset`` (r,), ``input_scale`` (r,)) beside
  ``NAME.json``, the model card (format version, network shape, rule count, input ranges, the training
  config, a description of the data, metrics, and the SHA-256 and size of the tensor file).

Loading into a network of another rule count works (the network resizes itself, spec §1). Every loader
checks before it changes anything: a corrupt, truncated or mismatched file, or one written by a newer
format version, raises :class:`CheckpointError` (a ``ValueError``) naming the file and the problem, and
the target network and learner are left as they were. Writes go to a temporary file first and are moved
into place, so an interrupted save never leaves a half-written file under the final name.
"""

from __future__ import annotations

import copy
import dataclasses
import datetime
import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from . import jsonio
from .network.gfnn import GFNN

__all__ = [
    "FORMAT_VERSION",
    "CheckpointError",
    "save_checkpoint",
    "read_checkpoint",
    "load_checkpoint",
    "resume",
    "export_model",
    "read_model_card",
    "load_model",
    "model_paths",
    "find_model",
    "load_init",
]

FORMAT_VERSION = 1
CHECKPOINT_KIND = "afnc-torch/checkpoint"
MODEL_KIND = "afnc-torch/gfnn"
_MODEL_TENSORS = ("centers", "widths", "weight", "input_offset", "input_scale")
_SPEC_KEYS = ("in_features", "out_features", "order", "normalize")


class CheckpointError(ValueError):
    """A checkpoint or exported model that cannot be used: corrupt, truncated, mismatched or too new."""


# ---------------------------------------------------------------------------------------------- helpers
def _spec(model: GFNN) -> dict[str, Any]:
    return {
        "in_features": model.in_features,
        "out_features": model.out_features,
        "order": model.order,
        "normalize": model.normalize,
        "num_rules": model.num_rules,
        "dtype": str(model.centers.dtype).removeprefix("torch."),
    }


def _check_model_type(model) -> None:
    if not isinstance(model, GFNN):
        raise TypeError(f"model must be a GFNN, got {type(model).__name__}")


def _check_spec(spec: Mapping, model: GFNN, where: str) -> None:
    """Raise unless the file's network shape (r, s, order, normalize) is the model's."""
    for key in _SPEC_KEYS:
        if key not in spec:
            raise CheckpointError(f"{where}: model description lacks {key!r}")
        ours = getattr(model, key)
        if spec[key] != ours:
            raise CheckpointError(f"{where}: file has {key}={spec[key]!r}, the network has {key}={ours!r}")


def _check_version(version, where: str) -> None:
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise CheckpointError(f"{where}: invalid format version {version!r}")
    if version > FORMAT_VERSION:
        raise CheckpointError(
            f"{where}: format version {version} is newer than this library's ({FORMAT_VERSION}); "
            "upgrade afnc-torch to read it"
        )


def _config_dict(config) -> dict[str, Any] | None:
    if config is None:
        return None
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return dataclasses.asdict(config)
    if isinstance(config, Mapping):
        return dict(config)
    raise TypeError(f"config must be a dataclass instance or a mapping, got {type(config).__name__}")


def _atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_path)`` then move the temporary file onto ``path`` (:func:`jsonio.atomic_write`)."""
    jsonio.atomic_write(path, write)


def _detached(state: Mapping[str, Any]) -> dict[str, Any]:
    return {k: (v.detach().clone() if isinstance(v, Tensor) else copy.deepcopy(v)) for k, v in state.items()}


def _snapshot(obj) -> dict[str, Any]:
    return copy.deepcopy(_detached(obj.state_dict()))


# ---------------------------------------------------------------------------------------------- resume
def save_checkpoint(
    path: str | os.PathLike,
    model: GFNN,
    learner=None,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Write a resume file (``.pt``) with the network, the learner's full state and its config.

    Args:
        path: the file to write (parents are created).
        model: the network.
        learner: optional, anything with ``state_dict()`` and a dataclass ``config`` (a ``GFNNLearner``).
        optimizer: optional optimiser whose ``state_dict`` is kept too (e.g. the gradient fine-tune).
        meta: JSON-like metadata (strings, numbers, lists, dicts) stored as is.
    Returns:
        the path written.
    """
    _check_model_type(model)
    path = Path(path)
    payload: dict[str, Any] = {
        "kind": CHECKPOINT_KIND,
        "format_version": FORMAT_VERSION,
        "model_spec": _spec(model),
        "model": _detached(model.state_dict()),
        "learner": None if learner is None else _detached(learner.state_dict()),
        "learner_config": None if learner is None else _config_dict(getattr(learner, "config", None)),
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "meta": dict(meta or {}),
    }
    _atomic_write(path, lambda tmp: torch.save(payload, tmp))
    return path


def read_checkpoint(path: str | os.PathLike, *, map_location="cpu") -> dict[str, Any]:
    """Read and validate a resume file without applying it; returns its payload dict.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a readable checkpoint (corrupt, truncated, not ours) or a newer version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"{path}: not a readable checkpoint (corrupt or truncated?): {exc}") from None
    if not isinstance(payload, dict) or payload.get("kind") != CHECKPOINT_KIND:
        raise CheckpointError(f"{path}: not an afnc-torch checkpoint")
    _check_version(payload.get("format_version"), str(path))
    for key in ("model_spec", "model"):
        if not isinstance(payload.get(key), dict):
            raise CheckpointError(f"{path}: checkpoint lacks its {key!r} entry")
    return payload


def load_checkpoint(
    path: str | os.PathLike,
    model: GFNN,
    learner=None,
    *,
    optimizer: torch.optim.Optimizer | None = None,
) -> dict[str, Any]:
    """Load a resume file into an existing network (any rule count), learner and optimiser.

    All or nothing: if any part is rejected (a learner built with another config, say), the network,
    learner and optimiser are restored to their state before the call and :class:`CheckpointError` is
    raised.

    Returns:
        the checkpoint's ``meta`` dict.
    """
    _check_model_type(model)
    payload = read_checkpoint(path, map_location=model.centers.device)
    where = str(path)
    _check_spec(payload["model_spec"], model, where)
    if learner is not None and payload.get("learner") is None:
        raise CheckpointError(f"{where}: checkpoint holds no learner state")
    if optimizer is not None and payload.get("optimizer") is None:
        raise CheckpointError(f"{where}: checkpoint holds no optimizer state")
    dtype = model.centers.dtype
    state = {k: (v.to(dtype) if isinstance(v, Tensor) and v.is_floating_point() else v)
             for k, v in payload["model"].items()}
    model_snapshot = _snapshot(model)
    learner_snapshot = None if learner is None else _snapshot(learner)
    optimizer_snapshot = None if optimizer is None else copy.deepcopy(optimizer.state_dict())
    try:
        model.load_state_dict(state)
        if learner is not None:
            learner.load_state_dict(payload["learner"])
        if optimizer is not None:
            optimizer.load_state_dict(payload["optimizer"])
    except Exception as exc:
        model.load_state_dict(model_snapshot)
        if learner is not None:
            learner.load_state_dict(learner_snapshot)
        if optimizer is not None:
            optimizer.load_state_dict(optimizer_snapshot)
        raise CheckpointError(f"{where}: checkpoint rejected, nothing changed: {exc}") from exc
    return dict(payload.get("meta") or {})


def resume(path: str | os.PathLike, *, dtype: torch.dtype | None = None, device=None):
    """Rebuild the network and its learner from a resume file alone.

    Returns:
        (model, learner, meta): a new ``GFNN`` with the file's shape and rules, a new ``GFNNLearner`` with
        the file's config and state (``None`` when the file holds no learner), and the ``meta`` dict.
    """
    payload = read_checkpoint(path)
    spec = payload["model_spec"]
    try:
        dtype = dtype or getattr(torch, spec.get("dtype", "float32"))
        model = GFNN(spec["in_features"], spec["out_features"], order=spec["order"],
                     normalize=spec["normalize"], dtype=dtype, device=device)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"{path}: invalid model description {spec!r}: {exc}") from None
    learner = None
    if payload.get("learner") is not None:
        from .learning import GFNNConfig, GFNNLearner

        cfg = payload.get("learner_config")
        if not isinstance(cfg, dict):
            raise CheckpointError(f"{path}: checkpoint holds learner state but no learner config")
        try:
            config = GFNNConfig.from_dict(cfg)
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: invalid learner config: {exc}") from None
        learner = GFNNLearner(model, config)
    meta = load_checkpoint(path, model, learner)
    return model, learner, meta


# ---------------------------------------------------------------------------------------------- export
def model_paths(stem: str | os.PathLike) -> tuple[Path, Path]:
    """(``NAME.safetensors``, ``NAME.json``) for ``models/NAME``, with or without either suffix."""
    stem = Path(stem)
    if stem.suffix in (".safetensors", ".json"):
        stem = stem.with_suffix("")
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


#: the models shipped inside the package (symbolic links to models/ in a source tree)
PACKAGE_MODELS = Path(__file__).resolve().parent / "_models"


def find_model(stem: str | os.PathLike) -> Path:
    """The export stem to read for ``stem``: itself when its card exists; otherwise, for a bare name
    (``two_link_inverse``) or ``models/NAME`` relative to a directory that has no such file, the model
    shipped inside the package (so the default works from any directory after ``pip install``).

    Raises:
        FileNotFoundError: neither exists (the message names both places).
    """
    st_path, card_path = model_paths(stem)
    if card_path.is_file():
        return card_path.with_suffix("")
    given = Path(stem)
    if not given.is_absolute() and given.parent in (Path("."), Path("models")):
        shipped = PACKAGE_MODELS / card_path.name
        if shipped.is_file():
            return shipped.with_suffix("")
        raise FileNotFoundError(f"no model card at {card_path}, and no model {card_path.stem!r} ships with "
                                f"the package ({PACKAGE_MODELS})")
    raise FileNotFoundError(f"no model card at {card_path}")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def export_model(
    stem: str | os.PathLike,
    model: GFNN,
    *,
    config: Any = None,
    data: Mapping[str, Any] | None = None,
    metrics: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> tuple[Path, Path]:
    """Export the network as ``NAME.safetensors`` plus its card ``NAME.json``.

    Args:
        stem: ``models/NAME`` (suffixes are added).
        model: the network; its tensors are written in its own dtype.
        config: the training config (a dataclass or a dict; stored via ``asdict``).
        data: a description of the training data (JSON-like).
        metrics: evaluation figures (JSON-like).
        extra: more card fields (JSON-like).
    Returns:
        the two paths written.
    """
    import safetensors.torch

    _check_model_type(model)
    st_path, card_path = model_paths(stem)
    tensors = {k: getattr(model, k).detach().to("cpu").contiguous().clone() for k in _MODEL_TENSORS}
    # one metadata entry: safetensors writes several in no fixed order, and exports should be
    # byte-reproducible
    blob = safetensors.torch.save(tensors, metadata={"format": f"{MODEL_KIND} v{FORMAT_VERSION}"})
    lo = (model.input_offset - model.input_scale).tolist()
    hi = (model.input_offset + model.input_scale).tolist()
    card = {
        "format": MODEL_KIND,
        "format_version": FORMAT_VERSION,
        "model": _spec(model),
        "num_rules": model.num_rules,
        "num_parameters": int(model.weight.numel()),
        "input_range": {"mins": lo, "maxs": hi},
        "config": _config_dict(config),
        "data": dict(data or {}),
        "metrics": dict(metrics or {}),
        "weights_file": st_path.name,
        "weights_sha256": _sha256(blob),
        "weights_bytes": len(blob),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    from ._version import __version__

    card["library_version"] = __version__
    card.update(dict(extra or {}))
    text = jsonio.dumps(card)  # standard JSON (non-finite floats as strings); fails here, before writing

    def write_blob(tmp):
        with open(tmp, "wb") as f:
            f.write(blob)

    def write_card(tmp):
        with open(tmp, "w") as f:
            f.write(text)

    _atomic_write(st_path, write_blob)
    _atomic_write(card_path, write_card)
    return st_path, card_path


def read_model_card(stem: str | os.PathLike) -> dict[str, Any]:
    """Read and validate ``NAME.json`` (format, version, shape); returns the card dict. ``stem`` is
    resolved by :func:`find_model` (a bare name can be a model shipped with the package)."""
    _, card_path = model_paths(find_model(stem))
    if not card_path.is_file():
        raise FileNotFoundError(f"no model card at {card_path}")
    try:
        card = jsonio.loads(card_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{card_path}: not a readable model card (corrupt or truncated?): {exc}") \
            from None
    if not isinstance(card, dict) or card.get("format") != MODEL_KIND:
        raise CheckpointError(f"{card_path}: not an afnc-torch model card")
    _check_version(card.get("format_version"), str(card_path))
    if not isinstance(card.get("model"), dict):
        raise CheckpointError(f"{card_path}: card lacks its 'model' description")
    for key in ("weights_sha256", "weights_bytes", "num_rules"):
        if key not in card:
            raise CheckpointError(f"{card_path}: card lacks {key!r}")
    return card


def _read_tensors(stem, card: Mapping[str, Any]) -> dict[str, Tensor]:
    import safetensors.torch

    st_path, card_path = model_paths(stem)
    if not st_path.is_file():
        raise FileNotFoundError(f"no model weights at {st_path}")
    blob = st_path.read_bytes()
    if len(blob) != card["weights_bytes"]:
        raise CheckpointError(
            f"{st_path}: {len(blob)} bytes, the card says {card['weights_bytes']} (truncated or replaced?)"
        )
    if _sha256(blob) != card["weights_sha256"]:
        raise CheckpointError(f"{st_path}: SHA-256 differs from the card's (corrupt or replaced?)")
    try:
        tensors = safetensors.torch.load(blob)
    except Exception as exc:
        raise CheckpointError(f"{st_path}: not a readable safetensors file: {exc}") from None
    if set(tensors) != set(_MODEL_TENSORS):
        raise CheckpointError(f"{st_path}: tensors {sorted(tensors)}, expected {sorted(_MODEL_TENSORS)}")
    u = tensors["centers"].shape[0] if tensors["centers"].ndim == 2 else -1
    if u != card["num_rules"]:
        raise CheckpointError(
            f"{st_path}: holds {u} rules, the card of {card_path.name} says {card['num_rules']}"
        )
    return tensors


def load_model(
    stem: str | os.PathLike,
    model: GFNN | None = None,
    *,
    dtype: torch.dtype | None = None,
    device=None,
) -> tuple[GFNN, dict[str, Any]]:
    """Load an exported model; into ``model`` when given (any rule count), else into a new ``GFNN``.

    The tensors are converted to the network's dtype and device. With a new network, ``dtype`` defaults to
    the file's. A rejected file leaves ``model`` unchanged.

    Returns:
        (model, card).
    Raises:
        FileNotFoundError: a file is missing.
        CheckpointError: corrupt or truncated files, a hash or size that disagrees with the card, a
            network of another shape (r, s, order, normalize), or a newer format version.
    """
    stem = find_model(stem)
    card = read_model_card(stem)
    tensors = _read_tensors(stem, card)
    spec = card["model"]
    where = str(model_paths(stem)[0])
    if model is None:
        try:
            dtype = dtype or getattr(torch, str(spec.get("dtype", "float32")))
            model = GFNN(spec["in_features"], spec["out_features"], order=spec["order"],
                         normalize=spec["normalize"], dtype=dtype, device=device)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise CheckpointError(f"{where}: invalid model description {spec!r}: {exc}") from None
    else:
        _check_model_type(model)
    _check_spec(spec, model, where)
    kw = {"dtype": model.centers.dtype, "device": model.centers.device}
    state = {k: t.to(**kw) for k, t in tensors.items()}
    try:
        model.load_state_dict(state)
    except (ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{where}: model rejected, network unchanged: {exc}") from exc
    return model, card


def load_init(path: str | os.PathLike, *, dtype: torch.dtype = torch.float64) -> tuple[GFNN, dict | None]:
    """A warm start (``--init``): ``(model, learner_state)``. An export (``models/NAME``, or a bare name
    of a model shipped in the package) gives ``(GFNN, None)``; a resume file (``.pt``, see
    :func:`save_checkpoint`) gives its network and its learner's ``state_dict()`` (None if it holds none).

    Raises:
        CheckpointError / FileNotFoundError: as :func:`load_model` and :func:`resume`.
    """
    if str(path).endswith(".pt"):
        model, learner, _ = resume(path, dtype=dtype)
        return model, None if learner is None else learner.state_dict()
    return load_model(path, dtype=dtype)[0], None
