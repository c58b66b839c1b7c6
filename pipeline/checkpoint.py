"""The one checkpoint writer and loader (train writes, predict / train --init read).

A checkpoint is a plain dict of tensors / dicts / lists / numbers / strings, loadable with
``torch.load(p, weights_only=True)`` (no code runs from the file): {"state_dict", "config" (model config,
``asdict``), "train_config", "epoch" (epochs completed), "optimizer", "scheduler", "metrics" (list of
per-epoch rows), "best_val_ade", "best_epoch", "bad_epochs", "rng", "stop_reason"}.

A *run reference* names a checkpoint: a run directory (its ``best.pt``), a ``.pt`` file, or
``pretrained`` (the model shipped with the package, ``pipeline/pretrained/``).
"""

from __future__ import annotations

import zipfile
from io import BytesIO
from pathlib import Path

import torch

from xtrack.model.base import TrajectoryModel
from xtrack.model.registry import PRETRAINED
from xtrack.pipeline import io
from xtrack.pipeline.errors import InputError

BEST = "best.pt"
LAST = "last.pt"
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"


def save_checkpoint(obj: dict, path: Path) -> None:
    """Write ``obj`` to ``path`` atomically (a crash never leaves a half-written checkpoint).

    Same object, same bytes: ``torch.save`` to a path names the zip's record folder after the file (here
    the temporary's random name); saved to a buffer, the folder is always ``archive``."""
    buf = BytesIO()
    torch.save(obj, buf)
    with io.atomic_path(path) as tmp:
        tmp.write_bytes(buf.getbuffer())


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


def load_checkpoint(path: str | Path) -> dict:
    """A checkpoint dict (weights_only load: no code runs from the file).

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
    return ck


def model_from_checkpoint(ckpt: dict, path: str | Path = "checkpoint") -> TrajectoryModel:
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


#: what a shipped (inference / fine-tuning) checkpoint keeps of a run's best.pt: no optimiser, scheduler or
#: RNG state (those only resume a run, and are two thirds of the file)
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
                "slots": int(meta["array_shapes"]["hist_traj"][0])}
    except (KeyError, TypeError, ValueError, IndexError):
        raise InputError(path, "not a windows artifact (no rate_hz / t_hist / t_fut / array_shapes metadata)") from None


def checkpoint_geometry(ck: dict) -> dict:
    """The window geometry a checkpoint was trained on (:data:`LEGACY_WINDOW` for one that predates it)."""
    g = ck.get("window")
    return {k: g[k] for k in GEOMETRY_KEYS} if isinstance(g, dict) and set(GEOMETRY_KEYS) <= set(g) else dict(LEGACY_WINDOW)


def _geometry_text(g: dict) -> str:
    return f"{g['rate_hz']:g} Hz, {g['t_hist']} history / {g['t_fut']} future steps, {g['slots']} slots"


def check_geometry(ck: dict, ck_path: str | Path, meta: dict, windows: str | Path) -> None:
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
    slim = {k: ck[k] for k in SHIPPED_KEYS if k in ck}
    save_checkpoint(slim, Path(dst))
    return slim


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
