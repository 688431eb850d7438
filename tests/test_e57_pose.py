"""An E57 pose's quaternion is normalised whatever its scale: one so large that its norm
overflows (1e308) is the rotation it names, not read as the identity."""

import re

import numpy as np
import pye57
import pytest

from mslcore import io
from tests.e57_files import N0, POSES, rewrite_xml, scan_data


def _with_rotation(path, values):
    with pye57.E57(str(path), mode="w") as image:
        image.write_scan_raw(scan_data(N0, 0), rotation=POSES[0][0], translation=POSES[0][1])
    rotation = "".join(f'<{a} type="Float">{v!r}</{a}>' for a, v in zip("wxyz", values))
    rewrite_xml(
        path,
        lambda xml: re.sub(
            r'<rotation type="Structure">.*?</rotation>',
            f'<rotation type="Structure">{rotation}</rotation>',
            xml,
            count=1,
            flags=re.S,
        ),
    )
    return io.read_cloud(path).points


@pytest.mark.parametrize("scale", [1e308, 1e200, 2.0])
def test_a_quaternion_of_any_scale_gives_the_rotation_it_names(tmp_path, scale):
    unit = _with_rotation(tmp_path / "unit.e57", (0.5**0.5, 0.5**0.5, 0.0, 0.0))
    scaled = _with_rotation(tmp_path / "scaled.e57", (scale, scale, 0.0, 0.0))
    assert len(scaled) == N0
    np.testing.assert_allclose(scaled, unit, atol=1e-9)
