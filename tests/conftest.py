"""Shared test fixtures.

Kernels are tested on every device listed in ``PDNSCD_TEST_DEVICES`` (comma separated,
default ``cpu``); on the GPU machine ``PDNSCD_TEST_DEVICES=cpu,cuda:0 pytest`` runs the same
tests on CUDA.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

DEVICES = [d.strip() for d in os.environ.get("PDNSCD_TEST_DEVICES", "cpu").split(",") if d.strip()]


@pytest.fixture(params=DEVICES)
def device(request):
    """A Warp device name to run kernels on."""
    import warp as wp

    wp.config.quiet = True
    wp.init()
    return request.param


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
