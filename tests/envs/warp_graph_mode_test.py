"""$DYNIN_WARP_GRAPH_MODE is checked before MJX or Warp is touched."""

import pytest

from dynin_jax.envs.mjx_libero.physics.mjx_backend import GRAPH_MODES, put_model_warp


def test_unknown_graph_mode_is_an_error_naming_the_variable(monkeypatch):
    monkeypatch.setenv("DYNIN_WARP_GRAPH_MODE", "sometimes")
    with pytest.raises(ValueError, match=r"DYNIN_WARP_GRAPH_MODE must be one of .*'none'.*got 'sometimes'"):
        put_model_warp(None)


def test_graph_modes_name_warps_enum():
    wp = pytest.importorskip("warp")
    assert {m.upper() for m in GRAPH_MODES} == set(wp.JaxCallableGraphMode.__members__)
