"""The checkpoint artifact: :class:`Checkpoint`, its one writer and loader (train writes, predict / train
--init read), and the run references that name one.

A checkpoint file is a plain dict of tensors / dicts / lists / numbers / strings (the fields of
:class:`Checkpoint` present, in their order), loadable with ``torch.load(p, weights_only=True)``: no code
runs from the file.

A *run reference* names a checkpoint: a run directory (its ``best.pt``), a ``.pt`` file, or
``pretrained`` (the model shipped with the package, ``pipeline/pretrained/``).
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from io import BytesIO
from pathlib import Path
from typing import Any

import torch

from xtrack.model.base import TrajectoryModel
from xtrack.model.registry import PRETRAINED
from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError

BEST = "best.pt"
LAST = "last.pt"
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"


@dataclass(frozen=True, eq=False)
class Checkpoint(Mapping):
    """One checkpoint: what ``train`` writes as ``best.pt`` / ``last.pt`` each epoch, and what every reader
    loads (:func:`load_checkpoint`).

    The fields are the file's keys, in the file's order (the order is part of the bytes: ``torch.save``
    pickles the dict in it). ``None`` means absent from the file: a shipped checkpoint (:data:`SHIPPED_KEYS`)
    has no resume state, and one written before a field existed lacks it. Read-only, it is also a Mapping of
    the keys present (``ck["config"]``, ``"window" in ck``, ``dict(ck)``: the file's dict)."""

    #: the weights that predict (with a weight average, the average's), input normalisation buffers included
    state_dict: dict[str, torch.Tensor]
    #: the model config, ``dataclasses.asdict`` (with "arch"): ``model.registry.config_from_dict`` rebuilds it
    config: dict[str, Any]
    #: ``TrainConfig`` as resolved (every recipe field filled), ``asdict``
    train_config: dict[str, Any] | None = None
    #: epochs completed
    epoch: int | None = None
    #: the optimiser's ``state_dict`` (resume only)
    optimizer: dict[str, Any] | None = None
    #: the LambdaLR scheduler's ``state_dict`` (resume only)
    scheduler: dict[str, Any] | None = None
    #: one row per epoch completed, ``schema.RUN_METRICS`` columns
    metrics: list[dict[str, float | int]] | None = None
    #: the lowest validation ADE so far, m, and the epoch (1-based) that reached it
    best_val_ade: float | None = None
    best_epoch: int | None = None
    #: epochs since the best one (early stopping's count; resume only)
    bad_epochs: int | None = None
    #: RNG states, {"torch": ByteTensor, "cuda": ByteTensor (CUDA runs)} (resume only)
    rng: dict[str, torch.Tensor] | None = None
    #: the training windows' geometry, {GEOMETRY_KEYS}: see :func:`checkpoint_geometry`
    window: dict[str, float | int] | None = None
    #: "epochs", "early_stopping", "max_minutes", or "running" (a run that has epochs left)
    stop_reason: str | None = None
    #: with a weight average (``ema_epochs > 0``): the raw weights, and the ``AveragedModel`` state (resume)
    train_state_dict: dict[str, torch.Tensor] | None = None
    ema: dict[str, torch.Tensor] | None = None
    #: keys of the file this version does not know, kept as read (they mean nothing to it)
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Checkpoint:
        """The checkpoint of a file's dict (``state_dict`` and ``config`` required: KeyError without)."""
        return cls(**{k: d[k] for k in _KEYS if k in d}, extra={k: v for k, v in d.items() if k not in _KEYS})

    def to_dict(self, keys: tuple[str, ...] | None = None) -> dict[str, Any]:
        """The file's dict: the keys present, in ``keys``' order (default: the fields' order)."""
        return {k: self[k] for k in (self if keys is None else keys) if k in self}

    def __getitem__(self, key: str) -> Any:
        if key in _KEYS:
            value = getattr(self, key)
            if value is None:
                raise KeyError(key)
            return value
        return self.extra[key]

    def __iter__(self) -> Iterator[str]:
        yield from (k for k in _KEYS if getattr(self, k) is not None)
        yield from self.extra

    def __len__(self) -> int:
        return sum(1 for _ in self)


#: the file keys, in order (every field but ``extra``)
_KEYS = tuple(f.name for f in fields(Checkpoint) if f.name != "extra")


def save_checkpoint(ck: Checkpoint, path: Path, keys: tuple[str, ...] | None = None) -> None:
    """Write ``ck`` to ``path`` atomically (a crash never leaves a half-written checkpoint); ``keys``: only
    those, in that order (:meth:`Checkpoint.to_dict`).

    Same checkpoint, same bytes: ``torch.save`` to a path names the zip's record folder after the file (here
    the temporary's random name); saved to a buffer, the folder is always ``archive``."""
    buf = BytesIO()
    torch.save(ck.to_dict(keys), buf)
    with io.atomic_path(path) as tmp:
        tmp.write_bytes(buf.getbuffer())


def cpu_state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """``module``'s state dict, detached, on the CPU: what a checkpoint's weight fields hold."""
    return {k: v.detach().cpu() for k, v in module.state_dict().items()}


def rng_state(device: torch.device) -> dict[str, torch.Tensor]:
    """The process's RNG states, as a checkpoint's ``rng`` holds them (CUDA's too on a CUDA device)."""
    st = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(device)
    return st


def restore_rng(st: dict[str, torch.Tensor], device: torch.device) -> None:
    """Set the RNG states :func:`rng_state` recorded (resume continues the run's random draws)."""
    torch.set_rng_state(st["torch"])
    if device.type == "cuda" and "cuda" in st:
        torch.cuda.set_rng_state(st["cuda"], device)


def resolve_run(ref: str | Path) -> Path:
    """The checkpoint file a run reference names (InputError when there is none)."""
    if str(ref) == PRETRAINED:
        p = PRETRAINED_DIR / BEST
        if not p.is_file():
            raise InputError(p, "the pretrained model is not part of this installation")
        return p
    p = Path(ref)
    if p.is_dir():
        if not (p / BEST).is_file():
            raise InputError(p, f"not a run directory: {BEST} missing")
        return p / BEST
    if p.suffix == ".pt" and p.is_file():
        return p
    raise InputError(p, "not a run directory, a .pt checkpoint or 'pretrained'")


def load_checkpoint(path: str | Path) -> Checkpoint:
    """The checkpoint in file ``path`` (weights_only load: no code runs from the file).

    The file is read once; its zip archive is checked member by member against the CRCs it records
    before torch sees it (``torch.load`` does not check them: a flipped bit would load and predict
    differently)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    io.check_file(path)
    data = path.read_bytes()
    try:
        with zipfile.ZipFile(BytesIO(data)) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError) as e:
        raise InputError(path, f"not a readable xtrack checkpoint (not a torch zip archive: {e})") from None
    except Exception as e:  # zlib / struct errors of a damaged archive
        raise InputError(path, f"not a readable xtrack checkpoint ({type(e).__name__}: {e})") from None
    if bad is not None:
        raise InputError(path, f"checkpoint is corrupt: member {bad} fails its CRC check")
    try:
        ck = torch.load(BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for a damaged or foreign file
        raise InputError(path, f"not a readable xtrack checkpoint ({type(e).__name__})") from None
    if not isinstance(ck, dict) or "state_dict" not in ck or "config" not in ck:
        raise InputError(path, "not an xtrack checkpoint (no state_dict / config)")
    return Checkpoint.from_dict(ck)


def model_from_checkpoint(ckpt: Checkpoint, path: str | Path = "checkpoint") -> TrajectoryModel:
    """Rebuild the model of a checkpoint from its saved config and weights."""
    from xtrack.model.registry import config_from_dict

    try:
        model = build(config_from_dict(dict(ckpt["config"])))
    except (KeyError, ValueError, TypeError) as e:
        raise InputError(path, f"checkpoint config does not match any known model ({one_line(e)})") from None
    try:
        res = model.load_state_dict(ckpt["state_dict"], strict=False)
    except (KeyError, RuntimeError, TypeError) as e:  # shape mismatches are RuntimeErrors
        raise InputError(path, f"checkpoint weights do not fit its model config ({one_line(e)})") from None
    if res.missing_keys or res.unexpected_keys:
        parts = [f"{len(keys)} {kind} (first: {keys[0]})" for kind, keys in
                 (("missing", res.missing_keys), ("unexpected", res.unexpected_keys)) if keys]
        raise InputError(path, f"checkpoint weights do not fit its model config: {', '.join(parts)}")
    return model


#: what a shipped (inference / fine-tuning) checkpoint keeps of a run's best.pt, in its files' order: no
#: optimiser, scheduler or RNG state (those only resume a run, and are two thirds of the file)
SHIPPED_KEYS = ("state_dict", "config", "train_config", "epoch", "metrics", "best_val_ade", "best_epoch",
                "stop_reason", "window")

# ----------------------------------------------------------------------------------------------------
# Window geometry: a checkpoint records the windows it was trained on ("window": rate, history and future
# steps, slots); predict refuses windows of another geometry (a 5 Hz model on 10 Hz windows, or on 2 s of
# history, predicts nonsense without any error).
GEOMETRY_KEYS = ("rate_hz", "t_hist", "t_fut", "slots")
#: the geometry of checkpoints written before they recorded one (the shipped model included; its
#: train_config.json names none either): every run then used the window stage's defaults of the time,
#: 5 Hz, 3 s of history (16 steps), 5 s ahead (25 steps), 9 slots
LEGACY_WINDOW = {"rate_hz": 5.0, "t_hist": 16, "t_fut": 25, "slots": 9}


def windows_geometry(meta: dict, path: str | Path | None = None) -> dict:
    """{"rate_hz", "t_hist", "t_fut", "slots"} of a windows artifact's metadata (InputError without them)."""
    try:
        return {"rate_hz": float(meta["rate_hz"]), "t_hist": int(meta["t_hist"]), "t_fut": int(meta["t_fut"]),
                "slots": int(meta["array_shapes"][schema.HIST_TRAJ][0])}
    except (KeyError, TypeError, ValueError, IndexError):
        raise InputError(path, "not a windows artifact (no rate_hz / t_hist / t_fut / array_shapes metadata)") from None


def checkpoint_geometry(ck: Checkpoint) -> dict:
    """The window geometry a checkpoint was trained on (:data:`LEGACY_WINDOW` for one that predates it)."""
    g = ck.window
    return {k: g[k] for k in GEOMETRY_KEYS} if isinstance(g, dict) and set(GEOMETRY_KEYS) <= set(g) else dict(LEGACY_WINDOW)


def _geometry_text(g: dict) -> str:
    return f"{g['rate_hz']:g} Hz, {g['t_hist']} history / {g['t_fut']} future steps, {g['slots']} slots"


def check_geometry(ck: Checkpoint, ck_path: str | Path, meta: dict, windows: str | Path) -> None:
    """InputError unless the windows of ``meta`` have the geometry the checkpoint was trained on."""
    want, have = checkpoint_geometry(ck), windows_geometry(meta, windows)
    same = abs(want["rate_hz"] - have["rate_hz"]) <= 1e-9 * want["rate_hz"] and all(
        want[k] == have[k] for k in GEOMETRY_KEYS[1:])
    if not same:
        raise InputError(windows, f"windows of {_geometry_text(have)} do not fit the model of {ck_path}, trained on "
                                  f"{_geometry_text(want)}: cut windows like its training windows (window "
                                  "--rate-hz, balance --history-s / --future-s) or train a model on these")


def export_weights(src: str | Path, dst: str | Path) -> dict:
    """Write the weights-only part of the checkpoint a run reference names to ``dst`` (``SHIPPED_KEYS``);
    it predicts and fine-tunes (``--init``) like the source, but cannot be resumed. Returns what it wrote."""
    path = resolve_run(src)
    ck = load_checkpoint(path)
    model_from_checkpoint(ck, path)  # refuse a checkpoint that does not rebuild before writing anything
    save_checkpoint(ck, Path(dst), SHIPPED_KEYS)
    return ck.to_dict(SHIPPED_KEYS)


def one_line(e: BaseException, limit: int = 200) -> str:
    """An exception's text on one line (torch's are multi-line), shortened at a word boundary."""
    text = " ".join(str(e).split()) or type(e).__name__
    if len(text) <= limit:
        return text
    return text[:limit].rsplit(" ", 1)[0] + " ..."


def build(cfg) -> TrajectoryModel:
    """``model.registry.build_model`` for the pipeline: the model, and no PyG template file left behind."""
    from xtrack.model.registry import build_model

    try:
        return build_model(cfg)
    finally:
        drop_template_files()


def drop_template_files() -> None:
    """Delete the source files torch-geometric generated for this process's message-passing classes.

    PyG 2.8 renders a ``propagate`` template per ``MessagePassing`` subclass (GATConv) into
    ``tempfile.gettempdir()`` with ``delete=False`` and imports it; the module stays loaded (its code is in
    memory), so the file is needed by nothing but ``inspect.getsource`` (TorchScript, which xtrack does not
    use). Without this every process that builds a model leaves a ``torch_geometric...propagate_*.py``
    in the temporary folder. Called right after each model is built, so even a killed process leaves none.
    """
    import sys
    import tempfile

    tmp = Path(tempfile.gettempdir()).resolve()
    for name, mod in list(sys.modules.items()):
        f = getattr(mod, "__file__", None)
        if name.startswith("torch_geometric.") and f and Path(f).name.startswith(name + "_") \
                and Path(f).parent.resolve() == tmp:
            Path(f).unlink(missing_ok=True)


def load_model(ref: str | Path) -> TrajectoryModel:
    """The trained model a run reference names (a run directory, a .pt checkpoint or "pretrained"), in
    eval mode: ``model(batch)`` with a ``WindowBatch`` from ``load_windows`` gives its ``ModelOutput``."""
    path = resolve_run(ref)
    model = model_from_checkpoint(load_checkpoint(path), path)
    return model.eval()
