"""The suite's parts (markers applied in tests/conftest.py) hold: an unmarked test cannot start a SITL."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.sitl_gcs import free_udp_port, sitl_process


def test_an_unmarked_test_cannot_start_a_sitl(tmp_path: Path, request: pytest.FixtureRequest) -> None:
    assert request.node.get_closest_marker("sitl") is None
    with pytest.raises(RuntimeError, match=r"mark it @pytest.mark.sitl"), sitl_process(tmp_path, free_udp_port()):
        pass

