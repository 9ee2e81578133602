"""Regression: the same collection command with the same seed gives the same arrays, bit for bit.

The hashes in ``data/dataset_hashes.json`` were recorded from these commands before the
environments' code was restructured; a change that alters any stored array (physics, rewards,
labels, observation layout, seeds, random draws) fails here and must be deliberate.
"""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from ma2cl.datasets.reader import open_dataset

HASHES = json.loads((Path(__file__).parent / "data" / "dataset_hashes.json").read_text())


def array_hashes(path: Path) -> dict[str, str]:
    """sha256, dtype and shape of every stored field of a dataset, read through the public reader."""
    ds = open_dataset(path)
    fields = ["obs", "actions", "reward", "terminated", "truncated", "global_state", "final_obs"]
    fields += [f"labels/{name}" for name in ds.spec.labels]
    out = {}
    for name in fields:
        a = np.ascontiguousarray(ds.read(name))
        out[name] = f"{hashlib.sha256(a.tobytes()).hexdigest()} {a.dtype} {list(a.shape)}"
    ds.close()
    return out


@pytest.mark.parametrize("name", sorted(HASHES))
def test_collection_is_bit_identical_to_the_recorded_one(name, tmp_path):
    from ma2cl.core.cli import main

    entry = HASHES[name]
    with pytest.raises(SystemExit) as e:
        main([*entry["command"], "--out", str(tmp_path / "ds"), "--no-progress"])
    assert e.value.code == 0
    assert array_hashes(tmp_path / "ds") == entry["arrays"]
