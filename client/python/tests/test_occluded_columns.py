"""Client.occluded_columns against a real server: the active lanes of ray columns packed by the
native extension straight into the shared-memory region (the doorbell) or into the request's
bytes, answers spread into the caller's array; equal to Client.occluded on the packed rays on
both transports, inactive lanes False, streams past batch_rays, a batch with nothing active,
and bad input refused before anything is sent, naming the lane or the argument."""
import numpy as np
import pytest

import srdh
from srdh import _native
import helpers


@pytest.fixture(scope="module")
def served():
    with helpers.server_module().ServerProcess(["--auto-rebuild", "false", "--sample-traffic", "0"]) as s, srdh.Client(s.address) as c:
        sid = c.upload_mesh(*helpers.soup())
        yield c, sid


def test_columns_answer_as_the_packed_rays_on_both_transports(served):
    c, sid = served
    rays = helpers.segments(20000)
    org, dir, maxt = helpers.columns(rays)
    active = np.random.default_rng(4).random(len(rays)) < 0.7
    want = c.occluded(sid, rays[active], tree="sah", transport="bytes")
    assert 0.05 < want.mean() < 0.95
    for transport in ("shm", "bytes"):
        out = np.ones(len(rays), np.bool_)
        info = {}
        got = c.occluded_columns(sid, org, dir, maxt, active=active, out=out, tree="sah", transport=transport, info=info)
        assert got is out and info["transport"] == transport and info["rays"] == active.sum()
        assert np.array_equal(out[active], want) and not out[~active].any(), transport
        assert all(info[k] >= 0 for k in ("pack", "call", "unpack"))
    # No mask: every lane; uint8 out; tmin given (0 here) as a column.
    out8 = np.zeros(len(rays), np.uint8)
    c.occluded_columns(sid, org, dir, maxt, tmin=np.zeros(len(rays), np.float32), out=out8, tree="sah", transport="shm")
    assert np.array_equal(out8.astype(bool), c.occluded(sid, rays, tree="sah"))


def test_past_batch_rays_a_stream_and_nothing_active_no_call(served):
    c, sid = served
    rays = helpers.segments(5000, seed=8)
    org, dir, maxt = helpers.columns(rays)
    active = np.arange(len(rays)) % 3 != 0
    want = c.occluded(sid, rays[active], tree="sah")
    for transport in ("shm", "bytes"):
        got = c.occluded_columns(sid, org, dir, maxt, active=active, batch_rays=1000, tree="sah", transport=transport)
        assert np.array_equal(got[active], want) and not got[~active].any()
    none = np.zeros(len(rays), np.bool_)
    info = {}
    got = c.occluded_columns(sid, org, dir, maxt, active=none, info=info)
    assert not got.any() and info["rays"] == 0


def test_bad_rays_and_arrays_are_refused_naming_the_lane_or_argument(served):
    c, sid = served
    rays = helpers.segments(3000, seed=9)
    org, dir, maxt = helpers.columns(rays)
    active = np.ones(len(rays), np.bool_)
    bad_dir = tuple(x.copy() for x in dir)
    for x in bad_dir:
        x[2345] = 0
    maxt_nan = maxt.copy()
    maxt_nan[17] = np.nan
    for transport in ("shm", "bytes"):
        with pytest.raises(ValueError, match=r"^ray 2345: direction is zero"):
            c.occluded_columns(sid, org, bad_dir, maxt, transport=transport)
        with pytest.raises(ValueError, match=r"^ray 17: tmin or tmax is NaN"):
            c.occluded_columns(sid, org, dir, maxt_nan, transport=transport)
    # An inactive bad lane is not sent, so not refused.
    active[2345] = False
    got = c.occluded_columns(sid, org, bad_dir, maxt, active=active)
    assert not got[2345]
    with pytest.raises(ValueError, match="float32"):
        c.occluded_columns(sid, org, dir, maxt.astype(np.float64))
    with pytest.raises(ValueError, match="not contiguous"):
        c.occluded_columns(sid, (org[0][::2], org[1][::2], org[2][::2]), dir, maxt)
    with pytest.raises(ValueError, match="dir x: 1500 elements"):
        c.occluded_columns(sid, org, (dir[0][:1500], dir[1], dir[2]), maxt)
    with pytest.raises(ValueError, match="out: 10 elements"):
        c.occluded_columns(sid, org, dir, maxt, out=np.zeros(10, np.bool_))
    with pytest.raises(ValueError, match="tree must be one of"):
        c.occluded_columns(sid, org, dir, maxt, tree="guess")


def test_the_native_helpers_check_their_bounds():
    rays = helpers.segments(100, seed=2)
    org, dir, maxt = helpers.columns(rays)
    active = np.ones(100, np.bool_)
    dest = np.zeros(32 * 100 + 8, np.uint8)
    assert _native.pack_rays(*org, *dir, None, maxt, active, dest, 8) == 100
    assert np.array_equal(dest[8:].view(np.float32).reshape(100, 8), rays)
    with pytest.raises(ValueError, match="100 rays take 3200 bytes at byte 12"):
        _native.pack_rays(*org, *dir, None, maxt, active, dest, 12)
    message, count = _native.request_bytes(b"\x0a\x01x", *org, *dir, None, maxt, None)
    assert count == 100
    from srdh.v1 import srdh_pb2 as pb
    req = pb.OccludedRequest.FromString(message)
    assert req.scene_id == "x" and req.rays == rays.tobytes()
    out = np.ones(100, np.bool_)
    bits = np.packbits(np.arange(50) % 2 == 1, bitorder="little")
    half = np.arange(100) < 50
    _native.unpack_answers(bits, 0, 50, half, out)
    assert np.array_equal(out[:50], np.arange(50) % 2 == 1) and not out[50:].any()
    with pytest.raises(ValueError, match="answers: 60 for 50 active lanes"):
        _native.unpack_answers(bits, 0, 60, half, out)
    with pytest.raises(ValueError, match="50 answers need 7 bytes at byte 2"):
        _native.unpack_answers(bits, 2, 50, half, out)


def test_skip_unsendable_answers_false_for_rays_the_server_would_refuse(served):
    c, sid = served
    rays = helpers.segments(4000, seed=11)
    org, dir, maxt = (tuple(x.copy() for x in v) if isinstance(v, tuple) else v.copy() for v in helpers.columns(rays))
    bad = {3: ("org", 0, np.nan), 40: ("dir", 1, np.inf), 41: ("org", 2, 2e18), 99: ("maxt", 0, -1.0), 100: ("maxt", 0, np.nan)}
    for lane, (what, k, v) in bad.items():
        (maxt if what == "maxt" else (org if what == "org" else dir)[k])[lane] = v
    for x in dir:
        x[7] = 0  # no direction
    lanes = sorted(bad) + [7]
    with pytest.raises(ValueError, match=r"^ray 3: origin is NaN"):
        c.occluded_columns(sid, org, dir, maxt)
    active = np.ones(len(rays), np.bool_)
    active[500:600] = False
    sent = np.ones(len(rays), np.bool_)
    sent[lanes] = False
    sent[500:600] = False
    want = c.occluded(sid, rays[sent], tree="sah")
    for transport in ("shm", "bytes"):
        info = {}
        got = c.occluded_columns(sid, org, dir, maxt, active=active, skip_unsendable=True, tree="sah", transport=transport, info=info)
        assert info["rays"] == sent.sum() and np.array_equal(got[sent], want) and not got[~sent].any()
    # The lanes sent are those mark_sendable marks (the rule LocalTracer's skip_invalid keeps).
    marks = np.zeros(len(rays), np.uint8)
    assert _native.mark_sendable(*org, *dir, None, maxt, active, marks) == sent.sum()
    assert np.array_equal(marks.astype(bool), sent)


def test_a_stream_packs_each_batch_where_it_is_sent_and_refuses_a_bad_ray_first(served):
    c, sid = served
    rays = helpers.segments(9000, seed=12)
    org, dir, maxt = helpers.columns(rays)
    active = np.random.default_rng(3).random(len(rays)) < 0.5
    want = c.occluded(sid, rays[active], tree="sah")
    for transport in ("shm", "bytes"):
        for batch_rays, in_flight in ((1000, 2), (777, 4), (4499, 1)):
            info = {}
            got = c.occluded_columns(sid, org, dir, maxt, active=active, batch_rays=batch_rays, in_flight=in_flight, tree="sah",
                                     transport=transport, info=info)
            assert np.array_equal(got[active], want) and not got[~active].any(), (transport, batch_rays)
            assert info["transport"] == transport and info["rays"] == active.sum()
        bad = maxt.copy()
        lane = int(np.flatnonzero(active)[3000])
        bad[lane] = -2
        with pytest.raises(ValueError, match=rf"^ray {lane}: tmin is greater than tmax"):
            c.occluded_columns(sid, org, dir, bad, active=active, batch_rays=1000, transport=transport)
    bounds = _native.batch_bounds(active, len(rays), 1000)
    assert bounds[0] == 0 and bounds[-1] == len(rays)
    assert all(active[lo:hi].sum() == 1000 for lo, hi in zip(bounds[:-2], bounds[1:-1]))
