"""Real recordings loaded with their real times (issue 22): the one EPFL loader every bench and test uses."""

import numpy as np

from tests.conftest import need_shared


def test_the_epfl_loader_gives_recording_holes_their_real_duration():
    """The files skip rows (one-step jumps of up to ~10 cm); taken as arange · dt they became 10 m/s jumps and a
    bench's start point sat 0.28 m RMS from the demo it came from. With the real times no demo moves faster,
    between two rows, than twice the fastest velocity the file itself stores for it."""
    need_shared("epfl_kuka_3d_kinesthetic")
    from benches.bench_refine import load_demos
    from benches.data import epfl_file, epfl_files
    files = epfl_files()
    assert len(files) >= 7
    n = 0
    for f in files:
        raw = epfl_file(f)
        for demo, (_, _, V) in zip(load_demos(f, label=f.stem), raw):
            speed = np.linalg.norm(np.diff(demo.positions, axis=0), axis=1) / np.diff(demo.t)
            assert speed.max() <= 2.0 * np.linalg.norm(V, axis=1).max() + 1e-6, (f.stem, speed.max())
            n += 1
    assert n == 86
