"""The bench's message schema: a JSON header, then one raw frame per array (ZeroMQ multipart).

Every message, request or reply, is a multipart ZeroMQ message::

    frame 0   UTF-8 JSON object: {"schema": 1, "type": "<message type>",
                                  "arrays": [{"name": "command_nm", "dtype": "float32",
                                              "shape": [21]}, ...],
                                  ... other fields of the type ...}
    frame 1.. the raw bytes of each array listed in "arrays", in that order (C order,
              little-endian; dtype float32 or float64)

Requests carry ``"client"`` (a string chosen by the client, the same across reconnections)
and one of :data:`REQUEST_TYPES`; replies have type ``"ok"`` or ``"error"`` (then
``"code"``, one of :data:`ERROR_CODES`, and ``"error"``, one line). The types, their fields and
arrays are in ``docs/testbed.md``. :func:`encode` and :func:`decode` are the only code that
reads or writes these bytes, for the server and the client alike.
"""

from __future__ import annotations

import json
import math

import numpy as np

from .protocol import SCHEMA_VERSION

#: Requests a server answers. The first two are open to every client; the others need control.
READ_ONLY_TYPES = ("describe", "state")
CONTROL_TYPES = ("apply", "grab", "step", "introduce_aberration", "inject_fault", "ping", "release")
REQUEST_TYPES = READ_ONLY_TYPES + CONTROL_TYPES
#: ``code`` of an error reply.
ERROR_CODES = ("bad_request", "schema", "busy", "watchdog", "dropped", "refused", "bench")
#: dtypes an array may have on the wire.
DTYPES = ("float32", "float64")
#: Largest array accepted, elements (a 4096 x 4096 image).
MAX_ELEMENTS = 4096 * 4096


class MessageError(ValueError):
    """A message that breaks the schema; ``code`` is one of :data:`ERROR_CODES`."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


def one_line(text: str) -> str:
    """``text`` on one line (newlines become ``" | "``), at most 300 characters."""
    line = " | ".join(s.strip() for s in str(text).splitlines() if s.strip())
    return line if len(line) <= 300 else line[:297] + "..."


def encode(header: dict, arrays: dict[str, np.ndarray] | None = None) -> list[bytes]:
    """A multipart message: ``header`` (with ``schema`` and ``arrays`` filled in) and the arrays.

    Parameters
    ----------
    header : dict
        JSON-serialisable fields; must hold ``"type"``.
    arrays : dict of str to ndarray, optional
        Named arrays, sent as float32 unless they are float64.
    """
    arrays = arrays or {}
    parts, specs = [], []
    for name, a in arrays.items():
        a = np.asarray(a)
        a = np.ascontiguousarray(a, a.dtype if a.dtype == np.float64 else np.float32)
        specs.append({"name": name, "dtype": str(a.dtype), "shape": list(a.shape)})
        parts.append(a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes())
    head = {**header, "schema": SCHEMA_VERSION, "arrays": specs}
    return [json.dumps(head, allow_nan=False).encode()] + parts


def error(code: str, message: str) -> list[bytes]:
    """An error reply: ``code`` (one of :data:`ERROR_CODES`) and a one-line message."""
    return encode({"type": "error", "code": code, "error": one_line(message)})


def _header(frame: bytes) -> dict:
    try:
        header = json.loads(bytes(frame).decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise MessageError("bad_request", "message frame 0 must be a UTF-8 JSON object "
                                          "(the header)") from None
    if not isinstance(header, dict):
        raise MessageError("bad_request", f"message header must be a JSON object, got "
                                          f"{type(header).__name__}")
    if header.get("schema") != SCHEMA_VERSION:
        raise MessageError("schema", f"message schema {header.get('schema')!r} is not supported: "
                                     f"this end speaks schema {SCHEMA_VERSION}")
    if not isinstance(header.get("type"), str):
        raise MessageError("bad_request", "message header needs 'type', a string")
    return header


def _array(spec, frame: bytes) -> tuple[str, np.ndarray]:
    if not (isinstance(spec, dict) and isinstance(spec.get("name"), str)):
        raise MessageError("bad_request", "each entry of 'arrays' must be an object with "
                                          "'name', 'dtype' and 'shape'")
    name, dtype, shape = spec["name"], spec.get("dtype"), spec.get("shape")
    if dtype not in DTYPES:
        raise MessageError("bad_request", f"array {name!r}: dtype must be one of {DTYPES}, got {dtype!r}")
    if not (isinstance(shape, list) and len(shape) <= 4
            and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise MessageError("bad_request", f"array {name!r}: shape must be a list of at most 4 "
                                          f"integers >= 0, got {shape!r}")
    n = math.prod(shape)
    if n > MAX_ELEMENTS:
        raise MessageError("bad_request", f"array {name!r}: at most {MAX_ELEMENTS} elements, got {n}")
    size = n * np.dtype(dtype).itemsize
    if len(frame) != size:
        raise MessageError("bad_request", f"array {name!r}: {dtype} {shape} needs {size} bytes, "
                                          f"its frame has {len(frame)}")
    return name, np.frombuffer(frame, np.dtype(dtype).newbyteorder("<")).reshape(shape)


def decode(frames: list[bytes]) -> tuple[dict, dict[str, np.ndarray]]:
    """``(header, arrays)`` of a multipart message, or :class:`MessageError` naming what is wrong.

    The arrays are read-only views of the frames, in native byte order values.
    """
    if not frames:
        raise MessageError("bad_request", "empty message")
    header = _header(frames[0])
    specs = header.get("arrays", [])
    if not isinstance(specs, list) or len(specs) != len(frames) - 1:
        raise MessageError("bad_request", f"header lists {len(specs) if isinstance(specs, list) else '?'} "
                                          f"array(s) but the message has {len(frames) - 1} array frame(s)")
    arrays = dict(_array(spec, frame) for spec, frame in zip(specs, frames[1:]))
    return header, arrays
