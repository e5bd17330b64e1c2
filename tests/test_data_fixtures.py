"""The scene writers of tests/helpers.py (the real 7-Scenes and Cambridge layouts) write the
number formats of the real files."""

import numpy as np

from helpers import write_seven_scenes


def test_fixture_pose_files_use_seven_scenes_number_format(tmp_path):
    write_seven_scenes(tmp_path / "scene", frames=1)
    text = (tmp_path / "scene" / "seq-01" / "frame-000000.pose.txt").read_text()
    assert "\t" in text and ("e-001" in text or "e+000" in text)
    assert np.isfinite(np.loadtxt(tmp_path / "scene" / "seq-01" / "frame-000000.pose.txt")).all()
