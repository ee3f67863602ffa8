"""The first start's kernel job reports each family it compiled, and the warper's kernels compile on their own."""

import asyncio
import subprocess
import sys

from stream.cli.warmup import FAMILIES, KernelJob


def test_kernel_job_reports_what_it_compiled() -> None:
    code = "print('noise'); print('compiled the warper', flush=True); print('compiled the beat tracker')"
    job = KernelJob(subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True))
    heard: list[tuple[str, float | None]] = []
    ok = asyncio.run(job.wait(lambda phase, detail, fraction: heard.append((detail, fraction))))
    assert ok and job.done == ["the warper", "the beat tracker"]
    assert heard and heard[-1] == (f"the warper, the beat tracker ({FAMILIES}/{FAMILIES})", 1.0)


def test_a_failed_job_says_so(caplog) -> None:
    job = KernelJob(subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"], stdout=subprocess.PIPE, text=True))
    assert asyncio.run(job.wait()) is False
    assert "exit 3" in caplog.text
