import os

os.environ.setdefault("RERUN_TELEMETRY", "0")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


def _devices():
    try:
        import warp as wp

        wp.config.log_level = wp.LOG_WARNING
        wp.init()
        return ["cpu"] + [str(d) for d in wp.get_cuda_devices()]
    except Exception:
        return ["cpu"]


DEVICES = _devices()


@pytest.fixture(params=DEVICES)
def device(request):
    """Each kernel test runs once per Warp device present (cpu here; cpu and cuda:0 on a GPU machine)."""
    return request.param


@pytest.fixture(scope="session")
def paper_vessel():
    from vascsim.core.vessel import VesselModel
    from vascsim.geometry.synth import synth_vessel

    sv = synth_vessel("paper")
    return VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30), name="paper")


@pytest.fixture(scope="session")
def curved_vessel():
    from vascsim.core.vessel import VesselModel
    from vascsim.geometry.synth import synth_vessel

    sv = synth_vessel("curved")
    return VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30), name="curved")


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(autouse=True, scope="session")
def _link_key_in_a_temp_dir(tmp_path_factory):
    """serve and console are keyed by default with the user's link key (created on first use): tests, and the
    processes they start, use one in a temporary folder, never the real ~/.config/vascsim/link.key."""
    mp = pytest.MonkeyPatch()
    mp.setenv("VASCSIM_LINK_KEY", str(tmp_path_factory.mktemp("config") / "vascsim" / "link.key"))
    yield
    mp.undo()
