"""Resumption state: where an epoch's global sample order stands, and whose order it is.

As in MosaicML Streaming, the state is the global number of positions consumed in the
current epoch, not per-rank or per-worker offsets: every rank and worker re-derives
its share of the remainder, so a run can resume with another world size, batch size
or worker count. With the same global batch (world size x batch size) the resumed
global batches are exactly those that would have followed.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from typing import Any, Mapping

from loaders.errors import ResumeError

STATE_VERSION = 1


def fingerprint(uri: str, commit: int, sampler: Mapping[str, Any]) -> str:
    """Identity of an epoch order: dataset URI + commit + every parameter that changes the order."""
    blob = json.dumps({"uri": uri, "commit": commit, "sampler": sampler}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


@dataclass
class LoaderState:
    """Epoch number and global positions consumed in it, tagged with the order's fingerprint."""

    epoch: int
    consumed: int
    fingerprint: str
    description: str = ""  # human-readable (URI, commit), for error messages
    version: int = STATE_VERSION

    def to_dict(self) -> dict[str, Any]:
        """The state as a plain dict (what state_dict() returns)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, state: Mapping[str, Any], expected: str, here: str, epoch_length: int) -> "LoaderState":
        """Validate a state_dict against this loader's fingerprint; ResumeError if it is not ours."""
        try:
            st = cls(
                **{k: state[k] for k in ("epoch", "consumed", "fingerprint")},
                description=state.get("description", ""),
                version=int(state.get("version", STATE_VERSION)),
            )
        except (KeyError, TypeError) as e:
            raise ResumeError(f"not a loader state_dict (missing {e})") from None
        if st.version != STATE_VERSION:
            raise ResumeError(f"state_dict version {st.version}, this loader reads version {STATE_VERSION}")
        if st.fingerprint != expected:
            raise ResumeError(
                f"state_dict is from another dataset or sampler ({st.description or 'unknown'}), not {here}: "
                "same URI, commit, clip_len, frame_step, cameras, seed, shuffle and mixing are needed"
            )
        if not (0 <= st.consumed <= epoch_length) or st.epoch < 0:
            raise ResumeError(f"state_dict position {st.consumed} outside the epoch of {epoch_length}")
        return st
