import numpy as np
import pytest

from depfusion.workers.evaluation import depth_quality


def test_depth_quality_by_hand():
    gt = np.full((2, 5), 10.0)
    gt[1, 4] = 0.0  # no true surface here
    depth = np.array([[10.0, 10.05, 10.2, 11.0, 0.0], [10.0, 10.0, 10.0, 10.0, 5.0]])
    visible = depth > 0
    q = depth_quality(depth, visible, gt)
    # compared: 8 pixels with errors 0, .005, .02, .1, 0, 0, 0, 0
    assert q["pixels"] == 8
    assert q["median"] == pytest.approx(0.0)
    assert q["within"] == pytest.approx(6 / 8)
    assert q["floaters"] == pytest.approx(1 / 8)
    assert q["coverage"] == pytest.approx(7 / 9)  # 9 true pixels, 7 within 5%
    assert q["invented"] == 1
    with pytest.raises(ValueError, match="one shape"):
        depth_quality(depth, visible, gt[:, :3])
