"""Loading user-supplied ONNX models with a clear error for a missing or malformed file."""

from __future__ import annotations

from pathlib import Path

import onnxruntime as ort

from omnimap_core.interfaces.errors import PluginError


def load_session(path: str, providers: list[str], who: str):
    """(session, inputs, outputs) of the ONNX model at ``path``; PluginError naming ``who`` and the file."""
    model = Path(str(path)).expanduser()
    if str(path) in ("", "???") or not model.is_file():
        raise PluginError(f"{who}: model file {path!r} does not exist (set its model_path to an exported .onnx file)")
    available = set(ort.get_available_providers())
    chosen = [p for p in providers if p in available] or ["CPUExecutionProvider"]
    try:
        session = ort.InferenceSession(str(model), providers=chosen)
    except Exception as exc:  # onnxruntime raises its own exception types for corrupt files
        raise PluginError(f"{who}: {model} is not a loadable ONNX model ({exc.__class__.__name__}: {exc})") from exc
    return session, session.get_inputs(), session.get_outputs()
