"""Recent timings summed up: p50 / p99 / max in milliseconds (for /healthz of the server and the relay)."""

from __future__ import annotations

from collections.abc import Collection

import numpy as np


def percentiles_ms(values_ms: Collection[float], digits: int = 2) -> dict[str, float | None]:
    """p50 / p99 / max of recent timings in milliseconds (None before there are any)."""
    if not values_ms:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None}
    a = np.fromiter(values_ms, float, len(values_ms))
    return {"p50_ms": round(float(np.percentile(a, 50)), digits), "p99_ms": round(float(np.percentile(a, 99)), digits),
            "max_ms": round(float(a.max()), digits)}
