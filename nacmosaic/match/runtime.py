"""Opening the exported graphs on ONNX Runtime, with the session settings every graph shares."""

from __future__ import annotations

from pathlib import Path

from nacbase.errors import ModelError, first_line

#: ONNX Runtime's own threads busy-wait for the next run by default. Between runs a match does
#: its dual softmax, patch sampling and fitting in numpy, and on a 2-core machine the spinning
#: threads took those cores: one 384 px window cost 0.65-0.72 s of CPU without spinning against
#: 0.78-0.97 with it, and 0.38-0.44 s of wall time against 0.40-0.50
ALLOW_SPINNING = "0"


def open_session(path: str | Path, providers: list[str] | None = None):
    """An ONNX Runtime session of the graph at ``path`` on ``providers`` (default CPU), its
    threads sleeping between runs. A file ONNX Runtime cannot load is a :class:`ModelError`
    naming it."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.add_session_config_entry("session.intra_op.allow_spinning", ALLOW_SPINNING)
    try:
        return ort.InferenceSession(str(path), sess_options=options,
                                    providers=list(providers or ["CPUExecutionProvider"]))
    except Exception as err:  # onnxruntime raises its own untyped errors for bad protobufs
        raise ModelError(f"{path}: not a loadable ONNX graph ({first_line(err, 160)})") from None
