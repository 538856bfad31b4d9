"""The zenoh session configuration of the recorder and the test publisher."""

from __future__ import annotations

import json
from typing import Any


def zenoh_config(connect: list[str] | None = None, listen: list[str] | None = None, multicast: bool = False) -> Any:
    """A peer-mode zenoh config; multicast and gossip scouting off unless asked (loopback tests)."""
    import zenoh

    cfg: dict[str, Any] = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": multicast}, "gossip": {"enabled": multicast}},
    }
    if connect:
        cfg["connect"] = {"endpoints": list(connect)}
    if listen:
        cfg["listen"] = {"endpoints": list(listen)}
    return zenoh.Config.from_json5(json.dumps(cfg))
