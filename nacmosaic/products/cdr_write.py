"""Writing CDR-layout products (for the samples and tests): a PDS3 attached label in the keyword
layout of the LROC NAC CDRs (``LRO-L-LROC-3-CDR-V1.0``, as ISIS ``lronac2pds`` writes them:
identification, imaging parameters, an IMAGE object with SCALING_FACTOR and the special values)
followed by 16-bit signed LSB lines. Stored counts are I/F / SCALING_FACTOR, rounded; invalid
pixels hold NULL (-32768). No geometry is written: a CDR carries none.
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nacbase.atomic import atomic_output

#: I/F per stored count in LROC NAC CDRs (1/32767, as lronac2pds writes)
CDR_SCALING_FACTOR = 3.0518509475997192e-05
#: PDS special values of 16-bit products; every valid count is at least VALID_MINIMUM
NULL, LOW_REPR, LOW_INSTR, HIGH_INSTR, HIGH_REPR = -32768, -32767, -32766, -32765, -32764
VALID_MINIMUM, VALID_MAXIMUM = -32752, 32767


@dataclass(frozen=True)
class CdrHeader:
    """The label fields that vary per product: ``product_id`` (``M...LC/RC``), ``frame_id``
    (LEFT/RIGHT), ``summing`` (1 or 2), times (UTC, ``YYYY-MM-DDThh:mm:ss.sss``), orbit number and
    line exposure (ms)."""

    product_id: str
    frame_id: str = "LEFT"
    summing: int = 1
    start_time: str = "2010-01-01T00:00:00.000"
    stop_time: str = "2010-01-01T00:00:01.000"
    orbit: int = 1
    exposure_ms: float = 0.3376
    version: str = "v1.8"


def cdr_label(header: CdrHeader, lines: int, samples: int, label_records: int) -> str:
    """The attached label text (without padding) for a ``lines`` x ``samples`` product."""
    record_bytes = 2 * samples
    h = header
    original = ("nacl" if h.frame_id.upper() == "LEFT" else "nacr") + f"{zlib.crc32(h.product_id.encode()):08x}"
    return f"""PDS_VERSION_ID               = PDS3

/*FILE CHARACTERISTICS*/
RECORD_TYPE                  = FIXED_LENGTH
RECORD_BYTES                 = {record_bytes}
FILE_RECORDS                 = {label_records + lines}
LABEL_RECORDS                = {label_records}
^IMAGE                       = {label_records + 1}

/*DATA IDENTIFICATION*/
DATA_SET_ID                  = "LRO-L-LROC-3-CDR-V1.0"
ORIGINAL_PRODUCT_ID          = {original}
PRODUCT_ID                   = {h.product_id}
MISSION_NAME                 = "LUNAR RECONNAISSANCE ORBITER"
MISSION_PHASE_NAME           = "NOMINAL MISSION"
INSTRUMENT_HOST_NAME         = "LUNAR RECONNAISSANCE ORBITER"
INSTRUMENT_HOST_ID           = LRO
INSTRUMENT_NAME              = "LUNAR RECONNAISSANCE ORBITER CAMERA"
INSTRUMENT_ID                = LROC
START_TIME                   = {h.start_time}
STOP_TIME                    = {h.stop_time}
ORBIT_NUMBER                 = {h.orbit}
PRODUCER_ID                  = LRO_LROC_TEAM
PRODUCER_INSTITUTION_NAME    = "ARIZONA STATE UNIVERSITY"
PRODUCT_TYPE                 = CDR
PRODUCT_VERSION_ID           = "{h.version}"

/*DATA DESCRIPTION*/
TARGET_NAME                  = "MOON"
RATIONALE_DESC               = "SYNTHETIC SAMPLE (nacmosaic)"
FRAME_ID                     = {h.frame_id.upper()}
DATA_QUALITY_ID              = "0"

/*IMAGING PARAMETERS*/
CROSSTRACK_SUMMING           = {h.summing}
BANDWIDTH                    = 300 <nm>
CENTER_FILTER_WAVELENGTH     = 600 <nm>
LINE_EXPOSURE_DURATION       = {h.exposure_ms:.6f} <ms>

/*DATA OBJECT*/
OBJECT                       = IMAGE
    LINES                    = {lines}
    LINE_SAMPLES             = {samples}
    SAMPLE_BITS              = 16
    SAMPLE_TYPE              = LSB_INTEGER
    UNIT                     = "Scaled I/F"
    SCALING_FACTOR           = {CDR_SCALING_FACTOR!r}
    OFFSET                   = 0
    VALID_MINIMUM            = {VALID_MINIMUM}
    VALID_MAXIMUM            = {VALID_MAXIMUM}
    NULL                     = {NULL}
    LOW_REPR_SATURATION      = {LOW_REPR}
    LOW_INSTR_SATURATION     = {LOW_INSTR}
    HIGH_INSTR_SATURATION    = {HIGH_INSTR}
    HIGH_REPR_SATURATION     = {HIGH_REPR}
END_OBJECT                   = IMAGE
END
"""


def write_cdr(path: str | os.PathLike, iof: np.ndarray, header: CdrHeader, valid: np.ndarray | None = None) -> Path:
    """Write the I/F image ``iof`` (lines x samples, float) as a CDR-layout product at ``path``
    (atomically); pixels where ``valid`` is False (or not finite) are NULL."""
    iof = np.asarray(iof, np.float64)
    lines, samples = iof.shape
    ok = np.isfinite(iof) if valid is None else (np.asarray(valid, bool) & np.isfinite(iof))
    counts = np.clip(np.round(np.where(ok, iof, 0.0) / CDR_SCALING_FACTOR), VALID_MINIMUM, VALID_MAXIMUM)
    stored = np.where(ok, counts, NULL).astype("<i2")
    record_bytes = 2 * samples
    n = 1  # label records: the fewest that hold the label (CRLF line ends, as PDS3 labels have)
    while len(label := cdr_label(header, lines, samples, n).replace("\n", "\r\n").encode("ascii")) > n * record_bytes:
        n += 1
    p = Path(path)
    with atomic_output(p, suffix=".IMG") as tmp:
        Path(tmp).write_bytes(label.ljust(n * record_bytes, b" ") + stored.tobytes())
    return p
