"""Issue 14: the TSDF memory estimate is honest (a measured peak within 1.5x of it) and the voxel size
it suggests when refusing passes the same limit."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

from velvet.errors import ConfigError
from velvet.tsdf import TSDFConfig, allocate_volume
from velvet.tsdf.volume import peak_memory_bytes

from .conftest import REPO, VELVET

#: The issue's bound: the measured peak lies within this factor of the estimate, both ways.
HONEST_FACTOR = 1.5


@pytest.fixture(scope="module")
def tiny_scan(tmp_path_factory):
    from velvet.datasets.synth import SynthConfig, synth_scan

    return synth_scan(tmp_path_factory.mktemp("mem") / "rec", config=SynthConfig(n_views=2).ideal(), seed=1)


def _peak_rss_bytes(args: list[str]) -> tuple[int, str]:
    """Run velvet in a child of a fresh interpreter; its peak RSS (ru_maxrss, Linux KiB) and stderr."""
    probe = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
             "sys.stderr.write(r.stderr); print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, r.returncode)")
    result = subprocess.run([sys.executable, "-c", probe, *VELVET, *args], capture_output=True, text=True, cwd=REPO,
                            timeout=900)
    kib, code = result.stdout.split()
    assert code == "0", result.stderr[-2000:]
    return int(kib) * 1024, result.stderr


def test_the_scan_estimate_is_within_1_5x_of_the_measured_peak(tiny_scan, tmp_path):
    peak, log = _peak_rss_bytes(["scan", str(tiny_scan), "--name", "b", "--db", str(tmp_path / "m.db"),
                                 "--voxel-size", "0.0015", "--no-track"])
    dims = [int(v) for v in re.search(r"\((\d+), (\d+), (\d+)\) voxels", log).groups()]
    estimate = peak_memory_bytes(dims, color=True)
    assert estimate / HONEST_FACTOR <= peak <= estimate * HONEST_FACTOR, (peak / 1e6, estimate / 1e6)


def test_a_refused_volume_suggests_a_voxel_size_that_passes():
    box = (np.zeros(3), np.array([0.3, 0.3, 0.3]))
    limit = int(0.6 * 1024**3)
    config = TSDFConfig(voxel_size_m=0.0002, truncation_m=0.001, truncation_neg_m=0.0006, max_memory_bytes=limit)
    with pytest.raises(ConfigError) as refused:
        allocate_volume(*box, config=config)
    suggested = float(re.search(r"--voxel-size ([0-9.]+)", str(refused.value)).group(1))
    assert suggested > 0.0002
    scale = suggested / 0.0002
    passing = TSDFConfig(voxel_size_m=suggested, truncation_m=0.001 * scale, truncation_neg_m=0.0006 * scale,
                         max_memory_bytes=limit)
    volume = allocate_volume(*box, config=passing)  # the suggestion itself fits
    assert peak_memory_bytes(volume.dims, color=True) <= limit
    finer = TSDFConfig(voxel_size_m=suggested - 0.0002, truncation_m=0.001 * scale, truncation_neg_m=0.0006 * scale,
                       max_memory_bytes=limit)
    with pytest.raises(ConfigError):  # and it is close to the finest that fits
        allocate_volume(*box, config=finer)


def test_a_limit_below_the_process_itself_says_so():
    config = TSDFConfig(max_memory_bytes=10 * 1024**2)
    with pytest.raises(ConfigError, match="below what the program itself needs"):
        allocate_volume(np.zeros(3), np.full(3, 0.1), config=config)
