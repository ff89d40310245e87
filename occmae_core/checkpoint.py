"""Checkpoints: written atomically, loaded with ``torch.load(weights_only=True)``, self-describing.

A checkpoint holds the model's state, the full configuration, the versions that wrote it and the spconv weight
layout; training checkpoints add the optimizer, scheduler, RNG and data position. Both the trainer and the node
load through :func:`load_model`.
"""
from __future__ import annotations

import os
import pickle
import re
import tempfile
from pathlib import Path
from typing import Any

import torch

from occmae_core import __version__
from occmae_core.config import OccMAEConfig
from occmae_core.errors import CheckpointError
from occmae_core.model.encoder import SPCONV_WEIGHT_LAYOUT
from occmae_core.model.occmae import OccupancyMAE

FORMAT = "occmae-checkpoint-1"


def versions() -> dict[str, str]:
    import spconv

    return {"occmae": __version__, "torch": str(torch.__version__), "spconv": str(getattr(spconv, "__version__", "?"))}


class CheckpointWriteError(OSError):
    """A checkpoint that could not be written (a full disk, say); the message names the file, the reason and the
    free space, and says that the previous checkpoint at that path is intact."""


def save_atomic(obj: dict[str, Any], path: str | Path) -> Path:
    """``torch.save`` to a temporary file in the same folder, fsync, rename over ``path``, fsync the folder: a
    crash (even SIGKILL) or a full disk leaves the previous checkpoint intact and loadable.

    Raises :class:`CheckpointWriteError` when the file system refuses the write.
    """
    import io
    import shutil

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # serialized in memory first: torch's zip writer turns a full disk into an opaque RuntimeError, a plain
    # write reports ENOSPC
    buf = io.BytesIO()
    torch.save(obj, buf)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMPORARY_SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(buf.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; a checkpoint is an ordinary file
        os.replace(tmp, path)
        folder = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(folder)  # the rename itself survives a power cut
        finally:
            os.close(folder)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and not isinstance(exc, CheckpointWriteError):
            free = shutil.disk_usage(path.parent).free
            previous = "the previous checkpoint there is intact" if path.exists() else "no earlier checkpoint there"
            raise CheckpointWriteError(exc.errno, f"cannot write checkpoint {path}: {exc.strerror or exc} "
                                       f"({free} bytes free in {path.parent}); {previous}") from exc
        raise
    return path


#: what :func:`save_atomic`'s temporary files end in; a SIGKILL mid-write leaves one behind
TEMPORARY_SUFFIX = ".tmp"


def remove_stale_temporaries(folder: Path) -> list[Path]:
    """Delete the temporary files a killed :func:`save_atomic` left in ``folder`` (``.NAME.pth.XXXX.tmp``);
    returns them."""
    stale = sorted(folder.glob(f".*.pth.*{TEMPORARY_SUFFIX}")) if folder.is_dir() else []
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def model_checkpoint(model: OccupancyMAE, **extra: Any) -> dict[str, Any]:
    """The minimal checkpoint of a model (what the node needs), plus ``extra`` entries."""
    return {"format": FORMAT, "config": model.config.to_dict(), "model": model.state_dict(), "versions": versions(),
            "spconv_weight_layout": SPCONV_WEIGHT_LAYOUT, **extra}


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load with ``weights_only=True`` and check the format and weight layout."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's message advises retrying with weights_only=False, which would run the file's code: never repeat it
        wanted = re.search(r"GLOBAL ([\w.]+)", str(exc))
        if wanted is None:  # not a request for code: a damaged or foreign file (torch's reason, not its advice)
            reason = next((ln.strip() for ln in str(exc).splitlines()[1:] if ln.strip() and "WeightsUnpickler" not in ln
                           and "documentation" not in ln), "unreadable pickle")
            raise CheckpointError(f"{path}: not a readable checkpoint ({reason})") from None
        raise CheckpointError(
            f"{path}: refused: the file asks to call {wanted.group(1) if wanted else 'code that is not plain data'} "
            "when loaded. occmae loads checkpoints as data only (tensors, numbers, strings) and never runs code "
            "from a file; re-create the checkpoint with occmae") from None
    except Exception as exc:  # torch raises assorted errors for truncated or foreign files
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an occmae checkpoint (format {ckpt.get('format') if isinstance(ckpt, dict) else type(ckpt).__name__!r})")
    layout = ckpt.get("spconv_weight_layout")
    if layout != SPCONV_WEIGHT_LAYOUT:
        raise CheckpointError(f"{path}: spconv weights stored as {layout!r}; this spconv uses {SPCONV_WEIGHT_LAYOUT!r}")
    return ckpt


# Settings added after checkpoints had been written, with the value that reproduces those checkpoints' models.
_BEFORE_THE_SETTING = {"decoder": {"shortcut": False, "zero_init": False}}


def checkpoint_config(ckpt: dict[str, Any]) -> OccMAEConfig:
    """The configuration stored in ``ckpt``; settings it predates take the value its model was built with."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in ckpt["config"].items()}
    for section, values in _BEFORE_THE_SETTING.items():
        for key, value in values.items():
            data.setdefault(section, {}).setdefault(key, value)
    return OccMAEConfig.from_dict(data)


def load_model(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[OccupancyMAE, dict[str, Any]]:
    """(model in eval mode, checkpoint dict) from a checkpoint file; the configuration comes from the file."""
    ckpt = load_checkpoint(path, map_location)
    model = OccupancyMAE(checkpoint_config(ckpt)).to(map_location)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: its weights do not fit its configuration ({exc})") from exc
    return model.eval(), ckpt
