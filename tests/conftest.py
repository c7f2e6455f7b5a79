"""Shared fixtures and the test device.

By default the ``device`` fixture runs a test on the CPU and, where present, on ``cuda:0``, and the tests that take
no ``device`` run on the CPU (``TEST_DEVICE = "cpu"``).

``LAYERED_SAFETY_TEST_DEVICE`` (e.g. ``cuda:0``) runs the whole suite on that one Warp device: the ``device``
fixture gives just it, ``TEST_DEVICE`` is it, and it becomes Warp's current device, so that what the tests build
with ``device=None`` lands there too. Tests marked ``cpu_only`` (they need Warp's CPU device: ``cpu_threads``, a
comparison against the CPU) are then skipped unless it is the CPU. For a machine whose Warp has no CPU compiler.
"""

import os

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING
wp.init()

_ENV = "LAYERED_SAFETY_TEST_DEVICE"
_CHOSEN = os.environ.get(_ENV, "").strip()

if _CHOSEN:
    try:
        _dev = wp.get_device(_CHOSEN)
    except Exception as exc:  # an unknown name, or a CUDA device that is not there
        raise pytest.UsageError(f"{_ENV}={_CHOSEN!r}: not a Warp device here ({exc})") from exc
    if _dev.is_cpu and not wp.is_cpu_available():
        raise pytest.UsageError(f"{_ENV}={_CHOSEN!r}: this Warp has no CPU backend")
    TEST_DEVICE = _dev.alias
    wp.set_device(TEST_DEVICE)
    DEVICES = [TEST_DEVICE]
else:
    TEST_DEVICE = "cpu"
    DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])

TEST_DEVICE_IS_CPU = wp.get_device(TEST_DEVICE).is_cpu
CHOSEN_BY_ENV = bool(_CHOSEN)  # a run pinned to one device (e.g. on a GPU machine without the dev tools)


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


def pytest_report_header(config):
    return f"layered-safety test device: {TEST_DEVICE} ({_ENV}={_CHOSEN or 'unset'}); device fixture: {DEVICES}"


def pytest_collection_modifyitems(config, items):
    """``@pytest.mark.cpu_only("why")``: skipped, with its reason, when the test device is not the CPU."""
    if TEST_DEVICE_IS_CPU:
        return
    for item in items:
        mark = item.get_closest_marker("cpu_only")
        if mark is not None:
            why = mark.args[0] if mark.args else mark.kwargs.get("reason", "needs Warp's CPU device")
            item.add_marker(pytest.mark.skip(reason=f"cpu_only: {why} ({_ENV}={TEST_DEVICE})"))
