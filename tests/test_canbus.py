import math
import threading
import time

import can
import numpy as np
import pytest

import online_lmn
from online_lmn import ConfigurationError
from online_lmn.canbus.adapter import REJECT_REASONS, TickAdapter
from online_lmn.canbus.demo import bus_round_trip
from online_lmn.canbus.database import LMNCodec, load_dbc
from online_lmn.canbus.e2e import crc8_j1850, e2e_crc
from online_lmn.canbus.encode import drive_frames
from online_lmn.canbus.publish import EST_SIGNALS as EST
from online_lmn.canbus.service import IdentifierService
from online_lmn.canbus.signal_map import load_signal_map
from online_lmn.simulator import NOISE_STD



@pytest.fixture(scope="module")
def codec():
    return LMNCodec()


@pytest.fixture(scope="module")
def ident(train_test):
    return online_lmn.VehicleIdentifier("extended").fit(train_test[0])


# ---------------------------------------------------------------- DBC and E2E
def test_crc8_j1850_check_value_and_data_id():
    assert crc8_j1850(b"123456789") == 0x4B  # the standard check value of CRC-8 SAE J1850
    payload = bytes(range(7)) + b"\x00"
    assert e2e_crc(0x6A0, payload) != e2e_crc(0x6A1, payload)


def test_own_dbc_cycle_times_units_ranges_resolutions(codec):
    db = load_dbc()  # strict load: no overlapping signals
    for name in ("LMN_WHEEL_SLIP", "LMN_STEERING", "LMN_MOTION", "LMN_ESTIMATE", "LMN_STATUS"):
        msg = db.get_message_by_name(name)
        assert msg.cycle_time == 100 and msg.length == 8
        assert {"COUNTER", "CRC"} <= {s.name for s in msg.signals}
    motion = db.get_message_by_name("LMN_MOTION")
    for sig, sd, wide, unit in (("VX", NOISE_STD["vx"], 80.0, "m/s"), ("AY", NOISE_STD["ay"], 15.0, "m/s^2"),
                                ("YAW_RATE", NOISE_STD["yaw_rate"], 1.5, "rad/s")):
        s = motion.get_signal_by_name(sig)
        assert s.scale < sd / 2 and s.unit == unit  # resolution finer than the sensor noise
        assert s.minimum <= -wide and s.maximum >= wide  # wide enough for real driving
        assert s.dbc.attributes["GenSigTimeoutTime"].value == 250
    slip = db.get_message_by_name("LMN_WHEEL_SLIP").get_signal_by_name("SLIP_FL")
    assert slip.scale <= 2e-4 and slip.maximum >= 0.5
    steer = db.get_message_by_name("LMN_STEERING").get_signal_by_name("STEER")
    assert steer.scale <= 1e-4 and steer.maximum >= 0.6 and steer.unit == "rad"


def test_codec_round_trip_crc_and_frame_id_remap():
    codec = LMNCodec(frame_ids={"LMN_ESTIMATE": 0x7B0})
    frame = codec.encode("LMN_ESTIMATE", {"VX_EST": 21.337, "AY_EST": -1.2345, "YAW_RATE_EST": 0.04321,
                                          "VX_EST_VALID": 1}, counter=5)
    assert frame.arbitration_id == 0x7B0 and codec.crc_ok("LMN_ESTIMATE", frame.data)
    d = codec.decode("LMN_ESTIMATE", frame.data)
    assert d["COUNTER"] == 5 and d["VX_EST"] == pytest.approx(21.337, abs=0.00125)
    assert d["AY_EST"] == pytest.approx(-1.2345, abs=0.0005)
    assert not codec.crc_ok("LMN_STATUS", frame.data)  # the data ID binds the CRC to the message
    corrupted = bytearray(frame.data)
    corrupted[2] ^= 0x10
    assert not codec.crc_ok("LMN_ESTIMATE", bytes(corrupted))
    with pytest.raises(ConfigurationError, match="collide"):
        LMNCodec(frame_ids={"LMN_ESTIMATE": 0x6A0})
    assert codec.encode("LMN_ESTIMATE", {"VX_EST": 500.0}).data and codec.clamped == 1


# ---------------------------------------------------------------- signal maps
def test_shipped_maps_load(tmp_path):
    ident_map = load_signal_map("identity")
    assert ident_map.timing == "cycle" and ident_map.provides >= {"slip_fl", "slip_fr", "steer", "vx", "ay"}
    rav4 = load_signal_map("toyota_rav4")
    assert rav4.timing == "resample" and rav4.slip is not None
    steer = rav4.sources["steer"]
    assert steer.value({"STEER_ANGLE": 16.88, "STEER_FRACTION": 0.0}) == pytest.approx(math.radians(1.0))
    assert rav4.sources["ay"].value({"ACCEL_Y": 2.0}) == -2.0  # Toyota's ACCEL_Y is positive to the right
    assert rav4.sources["yaw_rate"].value({"YAW_RATE": 10.0}) == pytest.approx(math.radians(10.0))
    slips = rav4.slip.values({"WHEEL_SPEED_FL": 101.0, "WHEEL_SPEED_FR": 99.0, "WHEEL_SPEED_RL": 100.0,
                              "WHEEL_SPEED_RR": 100.0})
    assert slips == pytest.approx({"slip_fl": 0.01, "slip_fr": -0.01})  # the rear axle is the reference


def test_a_rear_wheel_drive_cars_slips_come_from_wheel_speeds_and_through_convert(tmp_path, codec):
    """Issue 7, point 6: the maps derive the rear slips from wheel speeds too (``reference = "front"``: the undriven
    axle of a rear-wheel-drive car), and ``convert`` keeps the rear slips a map gives: it wrote the front slips
    alone, so no converted log could train a ``--drive rwd`` model."""
    from online_lmn.canbus.convert import convert_messages
    text = load_signal_map("toyota_rav4").path.read_text().replace("v_min = 1.0\n",
                                                                   'v_min = 1.0\nreference = "front"\n')
    (tmp_path / "rwd.toml").write_text(text)
    rwd = load_signal_map(tmp_path / "rwd.toml")
    assert rwd.slip.reference == "front" and {"slip_rl", "slip_rr"} <= rwd.provides
    slips = rwd.slip.values({"WHEEL_SPEED_FL": 100.0, "WHEEL_SPEED_FR": 100.0, "WHEEL_SPEED_RL": 103.0,
                             "WHEEL_SPEED_RR": 101.0})
    assert slips == pytest.approx({"slip_fl": 0.0, "slip_fr": 0.0, "slip_rl": 0.03, "slip_rr": 0.01})
    assert load_signal_map("toyota_rav4").provides.isdisjoint({"slip_rl", "slip_rr"})  # (front-wheel drive)
    (tmp_path / "bad.toml").write_text(text.replace('reference = "front"', 'reference = "left"'))
    with pytest.raises(ConfigurationError,
                       match=r"\[slip\]: reference must be 'rear' .*, 'front' .* or 'vx' .*, got 'left'"):
        load_signal_map(tmp_path / "bad.toml")
    # our own DBC carries the rear slips: a rear-wheel-drive drive, sent and converted back, keeps them
    drive = online_lmn.simulate(60, seed=3, params="rwd")
    table, _ = convert_messages(list(drive_frames(drive, codec)), load_signal_map("identity"), codec.db, codec)
    assert {"slip_rl", "slip_rr"} <= set(table.columns)
    for c in ("slip_rl", "slip_rr"):  # to the DBC's resolution
        assert np.abs(table[c].to_numpy() - drive[c].to_numpy()[:len(table)]).max() <= 0.000125 / 2 + 1e-12
    online_lmn.VehicleIdentifier("paper", training="one-step", drive="rwd").fit(table)


@pytest.mark.parametrize("text, match", [
    ('[signals.steer]\nmessage = "M"\nsignal = "S"\nunit = "furlong"\n', r"unit 'furlong'"),
    ('[signals.speed]\nmessage = "M"\nsignal = "S"\n', r"\[signals.speed\]: unknown signal"),
    ('[signals.steer]\nmessage = "M"\nsignal = "S"\nunit = "deg"\n', r"does not provide the input\(s\)"),
    ('[bus]\ntiming = "sometimes"\n', "timing must be"),
    ("[signals.steer\n", "not a valid TOML"),
])
def test_bad_signal_maps_name_file_and_key(tmp_path, text, match):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigurationError, match=match) as err:
        load_signal_map(p)
    assert "bad.toml" in str(err.value)


def test_map_signals_must_exist_in_dbc(tmp_path, codec):
    p = tmp_path / "m.toml"
    p.write_text('[signals.slip_fl]\nmessage="LMN_WHEEL_SLIP"\nsignal="SLIP_XX"\n'
                 '[signals.slip_fr]\nmessage="LMN_WHEEL_SLIP"\nsignal="SLIP_FR"\n'
                 '[signals.steer]\nmessage="LMN_STEERING"\nsignal="STEER"\nunit="rad"\n')
    with pytest.raises(ConfigurationError, match=r"has no signal\(s\) \['SLIP_XX'\]"):
        TickAdapter(load_signal_map(p), codec.db, lambda t: None, codec=codec)


# ---------------------------------------------------------------- the adapter, cycle timing
def _adapter(codec):
    ticks = []
    return TickAdapter(load_signal_map("identity"), codec.db, ticks.append, codec=codec), ticks


def test_cycle_ticks_and_lost_frames(default_df, codec):
    frames = list(drive_frames(default_df.iloc[:40], LMNCodec()))
    adapter, ticks = _adapter(codec)
    lost = {3 * 10 + 2, 3 * 20, 3 * 21, 3 * 22, 3 * 23}  # motion of cycle 10; slips of cycles 20-23
    adapter.feed(f for i, f in enumerate(frames) if i not in lost)
    assert len(ticks) == 40 and [t.index for t in ticks] == list(range(40))
    assert [t.counter for t in ticks] == [k % 16 for k in range(40)]
    t10 = ticks[10]
    assert not t10.complete and t10.sample["vx"] == ticks[9].sample["vx"]  # held within the 250 ms timeout
    # AUTOSAR-style E2E: a step of 2 (one lost frame: motion 9 -> 11) is accepted and the loss counted; a jump
    # beyond it (slips 19 -> 24) is a wrong sequence, rejected; so cycles 10 and 20-24 are incomplete
    assert adapter.stats["rejected_counter"] == 1 and adapter.stats["frames_lost"] == 1 + 4
    assert adapter.stats["incomplete_cycles"] == 6
    assert [t.complete for t in ticks[9:13]] == [True, False, True, True]
    # slips last arrived in cycle 19: held for 1 and 2 cycles (<= 250 ms), stale from the third
    assert ticks[20].sample["slip_fl"] == ticks[21].sample["slip_fl"] == ticks[19].sample["slip_fl"]
    assert all(math.isnan(ticks[k].sample["slip_fl"]) and "slip_fl" in ticks[k].stale for k in (22, 23, 24))
    assert ticks[25].complete and not math.isnan(ticks[25].sample["slip_fl"])
    st = adapter.stats
    assert st["frames"] == st["decoded"] + st["unknown"] + st["own"] + st["not_data"] + st["other_channel"] + sum(
        st[f"rejected_{r}"] for r in ("length", "decode", "range", "counter", "duplicate", "crc"))


def test_counter_check_follows_autosar_e2e_profile_1(default_df, codec, tmp_path):
    from online_lmn.canbus.e2e import counter_check
    assert counter_check(None, 5) == ("ok", 0) and counter_check(15, 0) == ("ok", 0)
    assert counter_check(14, 0) == ("ok", 1)  # one lost, tolerated
    assert counter_check(3, 3) == ("repeated", 0)
    assert counter_check(3, 6) == ("wrong_sequence", 2) and counter_check(3, 6, max_delta=3) == ("ok", 2)
    frames = list(drive_frames(default_df.iloc[:10], LMNCodec()))
    adapter, ticks = _adapter(codec)
    adapter.feed(frames[:8] + frames[7:])  # the steering frame of cycle 2, twice
    assert adapter.stats["rejected_duplicate"] == 1 and adapter.stats["rejected_counter"] == 0
    assert all(t.complete for t in ticks) and len(ticks) == 10
    m = tmp_path / "m.toml"
    m.write_text(load_signal_map("identity").path.read_text().replace("[bus]", "[bus]\nmax_delta_counter = 4"))
    assert load_signal_map(m).max_delta_counter == 4
    m.write_text(load_signal_map("identity").path.read_text().replace("[bus]", "[bus]\nmax_delta_counter = 0"))
    with pytest.raises(ConfigurationError, match="max_delta_counter must be an integer in 1 .. 15"):
        load_signal_map(m)


def test_missing_measurement_bit_means_virtual_sensor(default_df, ident, codec):
    df = default_df.iloc[1750:1800].reset_index(drop=True).copy()
    df.loc[20:29, "ay"] = float("nan")
    est = []
    service = IdentifierService(online_lmn.OnlineIdentifier(ident), load_signal_map("identity"), codec.db,
                                LMNCodec(), on_estimate=lambda t, e: est.append(e))
    service.process(drive_frames(df, LMNCodec()))
    assert len(est) == 50
    assert all(e["ay"].mode == "virtual-sensor" for e in est[20:30])
    assert est[35]["ay"].mode == "one-step"
    # vx's regressors include ay(k-1): during the outage vx too rests on a virtual value, though measured itself
    from online_lmn import Flags
    assert est[25]["vx"].flags & Flags.VIRTUAL and not est[25]["vx"].flags & Flags.OUTPUT_MISSING


def test_a_cycle_lost_whole_keeps_its_tick_and_a_longer_loss_is_a_gap(default_df, codec):
    frames = list(drive_frames(default_df.iloc[:40], LMNCodec()))  # three frames per cycle
    adapter, ticks = _adapter(codec)
    adapter.feed(f for i, f in enumerate(frames) if i // 3 != 10)  # every frame of cycle 10
    # the counters step by 2, within the tolerance: cycle 10 still gets its tick, nothing fresh in it (held within
    # the timeout), so the rows stay one per 100 ms and staleness counts that cycle
    assert len(ticks) == 40 and [t.counter for t in ticks] == [k % 16 for k in range(40)]
    assert not ticks[10].complete and ticks[10].sample == ticks[9].sample and not any(t.gap for t in ticks)
    assert ticks[9].t < ticks[10].t < ticks[11].t
    assert adapter.stats["incomplete_cycles"] == 1 and adapter.stats["gaps"] == 0
    adapter, ticks = _adapter(codec)
    adapter.feed(f for i, f in enumerate(frames) if not 10 <= i // 3 < 15)  # cycles 10-14: beyond the tolerance
    # cycle 15's frames are wrong sequences (rejected); the next tick, cycle 16's, follows an unknown gap
    assert [t.counter for t in ticks[9:11]] == [9, 0] and ticks[10].gap and ticks[10].complete
    assert sum(t.gap for t in ticks) == 1 and adapter.stats["gaps"] == 1 and len(ticks) == 40 - 6
    # a pause of frame time with the counters in step (two counter periods, 3.2 s: they cannot tell it)
    late = [f if i < 60 else can.Message(timestamp=f.timestamp + 3.2, arbitration_id=f.arbitration_id,
                                         data=f.data, is_extended_id=False) for i, f in enumerate(frames)]
    adapter, ticks = _adapter(codec)
    adapter.feed(late)
    assert len(ticks) == 40 and [t.index for t in ticks if t.gap] == [20]
    adapter, ticks = _adapter(codec)  # frame time going back (two logs joined), the counters in step
    adapter.feed([f if i < 48 else can.Message(timestamp=f.timestamp - 30.0, arbitration_id=f.arbitration_id,
                                               data=f.data, is_extended_id=False) for i, f in enumerate(frames)])
    assert len(ticks) == 40 and [t.index for t in ticks if t.gap] == [16]
    adapter, ticks = _adapter(codec)  # a replay at 1/16 of real time: 1.6 s between cycles, no gap
    adapter.feed(can.Message(timestamp=16 * f.timestamp, arbitration_id=f.arbitration_id, data=f.data,
                             is_extended_id=False) for f in frames)
    assert len(ticks) == 40 and not any(t.gap for t in ticks)


def test_a_pause_of_the_frames_is_a_gap_on_the_grid_not_a_burst_of_stale_ticks(default_df, codec, tmp_path):
    m = tmp_path / "grid.toml"
    m.write_text(load_signal_map("identity").path.read_text().replace('timing = "cycle"', 'timing = "resample"'))
    smap = load_signal_map(m)
    assert smap.timing == "resample"
    frames = list(drive_frames(default_df.iloc[:40], LMNCodec()))

    def paused(seconds):
        ticks = []
        adapter = TickAdapter(smap, codec.db, ticks.append, codec=codec)
        adapter.feed([f if i < 60 else can.Message(timestamp=f.timestamp + seconds, arbitration_id=f.arbitration_id,
                                                   data=f.data, is_extended_id=False) for i, f in enumerate(frames)])
        return ticks, adapter.stats
    # 5 s without a frame: every signal would be stale after its 250 ms timeout; rather than 50 stale ticks, all
    # emitted (and published) at once when the frames return, the grid starts anew after a gap
    ticks, stats = paused(5.0)
    gaps = [t for t in ticks if t.gap]
    assert len(gaps) == 1 and stats["gaps"] == 1 and gaps[0].t - ticks[gaps[0].index - 1].t > 5.0
    assert len(ticks) == 40 and not any(t.stale for t in ticks)
    ticks, stats = paused(0.1)  # within the timeouts: a tick more, held, and no gap
    assert len(ticks) == 41 and stats["gaps"] == 0 and not any(t.stale for t in ticks)
    # time going back (two logs joined): every frame until time caught up again went into one tick
    ticks, stats = paused(-30.0)
    assert len(ticks) == 40 and stats["gaps"] == 1 and ticks[20].gap and not ticks[20].stale
    assert abs(ticks[21].sample["vx"] - ticks[20].sample["vx"]) < 0.1  # the drive's own rows, one per tick


def test_a_measurement_marked_invalid_on_the_grid_is_missing_not_held(default_df, codec, tmp_path):
    """Grid timing skipped a NaN value (a measurement marked invalid by its validity bit): a tick whose frames of ay
    all said "invalid" held the last valid ay for up to its timeout, measured as far as the learner could tell. It
    is missing now (NaN, not stale: its frames came), held as missing, and measured again with the next valid frame."""
    m = tmp_path / "grid.toml"
    m.write_text(load_signal_map("identity").path.read_text().replace('timing = "cycle"', 'timing = "resample"'))
    df = default_df.iloc[:40].copy()
    df.loc[10:14, "ay"] = float("nan")  # sent with AY_VALID = 0
    ticks = []
    TickAdapter(load_signal_map(m), codec.db, ticks.append, codec=codec).feed(drive_frames(df, LMNCodec()))
    assert len(ticks) == 40 and not any(t.stale for t in ticks)
    ay = [t.sample["ay"] for t in ticks]
    assert all(math.isnan(v) for v in ay[10:15]) and not any(math.isnan(v) for v in ay[:10] + ay[15:])
    assert ay[15] == pytest.approx(df["ay"][15], abs=1e-3)


def test_a_slip_not_available_goes_out_as_sna_and_arrives_missing_not_zero(default_df, codec):
    """Our slip frame carries four slips and no validity bits: a drive table without the rear slips (a front-wheel-
    drive car's) went out with 0 for them, which a receiver read as measured; a NaN slip dropped the whole frame, so
    the other three went stale with it. The DBC now reserves raw -4096 of each slip, "SNA" (signal not available),
    as car makers' DBCs do: it goes out for a missing slip, and arrives as that slip alone missing."""
    from online_lmn.canbus.convert import convert_messages
    from online_lmn.canbus.decode import FrameDecoder
    front = default_df.iloc[:40].drop(columns=[c for c in ("slip_rl", "slip_rr") if c in default_df.columns])
    front.loc[5, "slip_fr"] = float("nan")
    frames = list(drive_frames(front, LMNCodec()))
    slip = [f for f in frames if f.arbitration_id == codec.frame_id["LMN_WHEEL_SLIP"]]
    assert len(slip) == 40 and len(frames) == 120  # every cycle's, the one with a NaN too
    raw = codec.messages["LMN_WHEEL_SLIP"].decode(slip[5].data, decode_choices=True)
    assert raw["SLIP_RL"] == raw["SLIP_RR"] == raw["SLIP_FR"] == "SNA" and raw["SLIP_FL"] != "SNA"
    _, values, _, _ = FrameDecoder(load_signal_map("identity"), codec.db, codec).decode(slip[5])
    assert [math.isnan(values[s]) for s in ("slip_fl", "slip_fr", "slip_rl", "slip_rr")] == [False, True, True, True]
    assert values["slip_fl"] == pytest.approx(front["slip_fl"][5], abs=1e-4)
    ticks = []
    adapter = TickAdapter(load_signal_map("identity"), codec.db, ticks.append, codec=codec)
    adapter.feed(frames)
    assert adapter.stats["decoded"] == 120 and adapter.stats["rejected_range"] == 0
    assert all(t.complete and not t.stale for t in ticks) and math.isnan(ticks[5].sample["slip_fr"])
    assert ticks[5].sample["slip_fl"] == pytest.approx(front["slip_fl"][5], abs=1e-4)
    # convert: the rear slips, never available, are no columns (they were columns of 0); the NaN front slip
    # interrupts the drive, and says so
    table, _ = convert_messages(frames[18:], load_signal_map("identity"), codec.db, codec)  # (rows 6 ..)
    assert "slip_rl" not in table.columns and "slip_rr" not in table.columns and len(table) == 34
    with pytest.raises(online_lmn.DataValidationError,
                       match=r"slip_fr without a measurement \(marked invalid or not available\) in 1 tick"):
        convert_messages(frames, load_signal_map("identity"), codec.db, codec)
    # the DBC's range keeps its other values: the most negative slip that is one goes out clamped, as before
    low = LMNCodec()
    f = low.encode("LMN_WHEEL_SLIP", {"SLIP_FL": -0.6, "SLIP_FR": 0.0, "SLIP_RL": 0.0, "SLIP_RR": 0.0}, 0)
    assert low.clamped == 1 and low.decode("LMN_WHEEL_SLIP", f.data)["SLIP_FL"] == pytest.approx(-0.511875)
    with pytest.raises(ValueError, match="LMN_MOTION.VX: cannot encode nan"):  # no SNA there: its validity bit
        low.encode("LMN_MOTION", {"VX": float("nan")}, 0)


def test_a_steering_angle_not_available_goes_out_as_sna_and_arrives_missing_not_held(default_df, ident, codec):
    """A NaN steering angle dropped its frame: the receiver held the last angle as measured until the timeout (the
    learner learned from it), counted the next frame's counter step as a frame lost, and left the cycle incomplete.
    It goes out as SNA (raw -32768) now: the tick is complete, its steering angle missing, the input held (flagged,
    nothing learned), and measured again with the next frame."""
    df = default_df.iloc[1750:1800].reset_index(drop=True).copy()
    df.loc[20:22, "steer"] = float("nan")
    frames = list(drive_frames(df, LMNCodec()))
    assert len(frames) == 150  # every cycle's three
    steering = [f for f in frames if f.arbitration_id == codec.frame_id["LMN_STEERING"]]
    assert codec.messages["LMN_STEERING"].decode(steering[21].data, decode_choices=True)["STEER"] == "SNA"
    adapter, ticks = _adapter(codec)
    adapter.feed(frames)
    st = adapter.stats
    assert st["frames_lost"] == st["incomplete_cycles"] == st["rejected_range"] == st["stale_signals"] == 0
    assert all(t.complete and not t.stale for t in ticks) and len(ticks) == 50
    assert [math.isnan(t.sample["steer"]) for t in ticks[19:24]] == [False, True, True, True, False]
    assert ticks[23].sample["steer"] == pytest.approx(df["steer"][23], abs=1e-5)
    # served: the steering angle is held at its last value, flagged, and no network learns from those ticks
    est = []
    online = online_lmn.OnlineIdentifier(ident)
    service = IdentifierService(online, load_signal_map("identity"), codec.db, LMNCodec(),
                                on_estimate=lambda t, e: est.append(e))
    service.process(frames)
    assert len(est) == 50 and online.counters_["invalid_inputs"] == 3
    from online_lmn import Flags
    steered = [o for o, spec in ident.specs_.items() if "steer" in {s for t in spec.terms for s, _, _ in t.parts}]
    assert set(steered) == {"ay", "yaw_rate"}  # (the extended preset's vx reads no steering angle)
    for e in est[20:23]:
        assert all(e[o].mode == "held" and e[o].flags & Flags.INPUT_INVALID and e[o].flags & Flags.NOT_UPDATED
                   for o in steered), e
        assert e["vx"].mode == "one-step" and e["vx"].flags == 0
    assert all(e[o].mode == "one-step" for e in est[30:] for o in e)
    # the DBC's range keeps its other values: the most negative angle that is one goes out clamped
    low = LMNCodec()
    f = low.encode("LMN_STEERING", {"STEER": -0.7}, 0)
    assert low.clamped == 1 and low.decode("LMN_STEERING", f.data)["STEER"] == pytest.approx(-0.65534)


def test_the_service_starts_the_lag_history_afresh_after_a_gap(default_df, ident, codec, caplog, tmp_path):
    df = default_df.iloc[1700:1760].reset_index(drop=True)
    frames = list(drive_frames(df, LMNCodec()))
    est = []
    service = IdentifierService(online_lmn.OnlineIdentifier(ident), load_signal_map("identity"), codec.db,
                                LMNCodec(), on_estimate=lambda t, e: est.append(e), record=tmp_path / "rec.csv")
    with caplog.at_level("WARNING", logger="online_lmn.canbus.service"):
        service.process(f for i, f in enumerate(frames) if not 30 <= i // 3 < 35)
    service.close()
    import pandas as pd
    assert pd.read_csv(tmp_path / "rec.csv")["gap"].tolist() == [0] * 30 + [1] + [0] * 23  # --record says where
    lag = service.online.max_lag
    # cycles 30-35 are missing (the frames of 35 rejected as wrong sequences): 54 ticks, the one after it warming up
    assert len(est) == 54 and service.stats()["ticks"]["gaps"] == 1
    assert [e["ay"].mode for e in est[30:30 + lag + 1]] == ["warmup"] * lag + ["one-step"]
    assert est[29]["ay"].mode == "one-step" and "a gap before it" in caplog.text
    # without the gap the same ticks would have read lags from before it: the learner's counters say warm-up
    assert service.online.counters_["warmup"] == 2 * lag


def test_wall_clock_deadline_flushes_a_silent_bus(default_df, codec):
    adapter, ticks = _adapter(codec)
    frames = list(drive_frames(default_df.iloc[:3], LMNCodec()))
    for f in frames[:-1]:  # the last motion frame never comes
        adapter.on_message_received(f)
    assert len(ticks) == 2
    assert adapter.flush(now=1e18) == 1 and len(ticks) == 3 and not ticks[2].complete


# ---------------------------------------------------------------- in-process integration on a virtual bus
def test_replayed_default_test_data_equals_online_identifier(train_test, ident, codec):
    """Issue 4: published estimates equal OnlineIdentifier on the same data within the DBC's quantisation, no tick
    lost (replay -> virtual bus -> service -> estimate frames, as online-lmn demo runs it)."""
    test = train_test[1]
    trip = bus_round_trip(ident, test, rate=20.0)
    est, status = trip["estimates"], trip["status"]
    assert trip["ticks_lost"] == 0 and len(est) == len(test) == len(status) and trip["bad_crc"] == 0
    assert [e["COUNTER"] for e in est] == [k % 16 for k in range(len(test))]
    unquantised = online_lmn.OnlineIdentifier(ident).run(test)
    for o, sig in EST.items():
        got = np.array([e[sig] if e[f"{sig}_VALID"] else np.nan for e in est])
        want = trip["reference"][o].to_numpy()
        assert np.array_equal(np.isnan(got), np.isnan(want))
        half = codec.resolution("LMN_ESTIMATE", sig) / 2
        assert np.nanmax(np.abs(got - want)) <= half * (1 + 1e-9)
        # and against the run on the unquantised data: within the inputs' quantisation as it propagates
        assert np.nanmax(np.abs(got - unquantised[o].to_numpy())) < 0.5 * NOISE_STD[o]
    st = trip["stats"]
    assert st["frames"]["decoded"] == trip["frames_sent"] == 3 * len(test) and st["frames"]["rejected_total"] == 0
    assert st["ticks"]["incomplete_cycles"] == 0
    assert all(s["MODE_AY"] == 0 for s in status[2:]) and status[0]["MODE_AY"] == 3  # one-step after warm-up


def test_replay_speed_does_not_change_estimates(train_test, ident):
    part = train_test[1].iloc[:200]
    fast = bus_round_trip(ident, part, rate=0.0)["estimates"]
    paced = bus_round_trip(ident, part, rate=50.0)["estimates"]
    assert fast == paced and len(fast) == 200


# ---------------------------------------------------------------- fuzz
def test_fuzz_100k_random_frames(ident, default_df):
    """No exception escapes, the counters add up, no NaN is ever published."""
    rng = np.random.default_rng(2024)
    codec = LMNCodec()
    published = []

    class Sink:
        def send(self, msg):
            published.append(msg)

    service = IdentifierService(online_lmn.OnlineIdentifier(ident), load_signal_map("identity"), codec.db,
                                LMNCodec(), bus=Sink())
    valid = list(drive_frames(default_df.iloc[:400], LMNCodec()))
    ids = [0x6A0, 0x6A1, 0x6A2, 0x6B0, 0x6B1, 0x000, 0x7FF, 0x123, 0x6A3]
    receive = service.adapter.on_message_received
    n = 100_000
    for k in range(n):
        r = rng.random()
        if r < 0.2:  # a real frame, sometimes with a flipped bit (bad CRC) or replayed out of order
            f = valid[int(rng.integers(len(valid)))]
            data = bytearray(f.data)
            if rng.random() < 0.5:
                data[int(rng.integers(8))] ^= 1 << int(rng.integers(8))
            msg = can.Message(arbitration_id=f.arbitration_id, data=bytes(data), timestamp=k * 1e-3,
                              is_extended_id=False)
        else:
            length = int(rng.integers(0, 9))
            msg = can.Message(arbitration_id=int(rng.choice(ids)) if r < 0.7 else int(rng.integers(0, 0x800)),
                              data=rng.integers(0, 256, length, dtype=np.uint8).tobytes(), timestamp=k * 1e-3,
                              is_remote_frame=bool(rng.random() < 0.01), is_extended_id=bool(rng.random() < 0.05))
        receive(msg)
    service.adapter.finish()
    st = service.adapter.stats
    assert st["frames"] == n
    rejected = sum(st[f"rejected_{r}"] for r in REJECT_REASONS)
    assert st["frames"] == st["decoded"] + st["unknown"] + st["own"] + st["not_data"] + st["other_channel"] + rejected
    assert st["sink_errors"] == 0 and st["internal_errors"] == 0
    assert st["rejected_length"] > 0 and st["rejected_crc"] > 0 and st["rejected_counter"] > 0
    assert st["ticks"] > 0 and len(published) == 2 * st["ticks"]
    for msg in published:
        if msg.arbitration_id == codec.frame_id["LMN_ESTIMATE"]:
            d = codec.decode("LMN_ESTIMATE", msg.data)
            assert all(math.isfinite(v) for v in d.values())
    online = service.online
    assert np.isfinite(online.leaves_.theta_).all() and np.isfinite(online.leaves_.P_).all()


# ---------------------------------------------------------------- robustness of the listener
class _FlakyBus(can.BusABC):
    """A bus whose recv sometimes raises, as udp_multicast does on a malformed datagram."""

    def __init__(self, frames, **kw):
        super().__init__(channel="flaky", **kw)
        self._frames = list(frames)
        self._k = 0

    def _recv_internal(self, timeout):
        self._k += 1
        if self._k % 7 == 0:
            raise can.CanOperationError("could not unpack received message")
        if self._frames:
            return self._frames.pop(0), False
        time.sleep(min(timeout or 0.01, 0.01))
        return None, False

    def send(self, msg, timeout=None):
        pass


def test_recv_errors_do_not_stop_the_service(ident, train_test):
    frames = list(drive_frames(train_test[1].iloc[:100], LMNCodec()))
    bus = _FlakyBus(frames)
    codec = LMNCodec()
    service = IdentifierService(online_lmn.OnlineIdentifier(ident), load_signal_map("identity"), codec.db, codec,
                                bus=bus)
    th = threading.Thread(target=service.serve, args=(bus,), kwargs={"max_ticks": 100})
    th.start()
    th.join(timeout=30)
    assert not th.is_alive()
    st = service.stats()
    assert st["ticks_processed"] == 100 and st["frames"]["recv_errors"] > 10
    bus.shutdown()


def test_rejections_are_logged_rate_limited(codec, caplog):
    adapter, _ = _adapter(codec)
    bad = can.Message(arbitration_id=0x6A0, data=b"\x00" * 3, is_extended_id=False)
    with caplog.at_level("WARNING", logger="online_lmn.canbus.adapter"):
        for _ in range(1000):
            adapter.on_message_received(bad)
    assert adapter.stats["rejected_length"] == 1000
    lines = [r for r in caplog.records if "rejected frame (length)" in r.getMessage()]
    assert 1 <= len(lines) <= 2
    assert "LMN_WHEEL_SLIP" in lines[0].getMessage() and "3 bytes" in lines[0].getMessage()


def test_frame_ids_can_be_moved_off_a_cars_ids(ident, train_test):
    moved = {"LMN_WHEEL_SLIP": 0x700, "LMN_STEERING": 0x701, "LMN_MOTION": 0x702, "LMN_ESTIMATE": 0x710,
             "LMN_STATUS": 0x711}
    codec = LMNCodec(frame_ids=moved)
    frames = list(drive_frames(train_test[1].iloc[:30], LMNCodec(frame_ids=moved)))
    assert {f.arbitration_id for f in frames} == {0x700, 0x701, 0x702}
    published = []

    class Sink:
        def send(self, msg):
            published.append(msg)
    service = IdentifierService(online_lmn.OnlineIdentifier(ident), load_signal_map("identity"), codec.db, codec,
                                bus=Sink())
    service.process(frames + list(drive_frames(train_test[1].iloc[:3], LMNCodec())))  # old ids: unknown now
    assert service.adapter.stats["ticks"] == 30 and service.adapter.stats["unknown"] == 9
    assert {m.arbitration_id for m in published} == {0x710, 0x711}
    assert all(codec.crc_ok(codec.by_frame_id[m.arbitration_id], m.data) for m in published)


def test_a_failing_tick_sink_is_counted_apart_from_frame_rejections(default_df, codec, caplog):
    calls = []

    def sink(tick):
        calls.append(tick.index)
        if tick.index == 3:
            raise RuntimeError("publish failed")
    adapter = TickAdapter(load_signal_map("identity"), codec.db, sink, codec=codec)
    adapter.feed(drive_frames(default_df.iloc[:8], LMNCodec()))
    st = adapter.stats
    assert calls == list(range(8))  # the ticks after the failure still arrive
    assert st["sink_errors"] == 1 and st["internal_errors"] == 0
    assert sum(st[f"rejected_{r}"] for r in REJECT_REASONS) == 0
    assert "the tick sink failed: RuntimeError: publish failed" in caplog.text
    assert "rejected frame" not in caplog.text
