"""Tests for the NFQ1 serial protocol, the SerialPlant client and the simulated board."""

from __future__ import annotations

import functools
import io
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from board_process import start_board
from nfqdrive.plants import Plant
from nfqdrive.plants.dc_motor import DCMotor, MotorParams
from nfqdrive.plants.protocol import ReadingLimits, declared_limits
from nfqdrive.plants.serial_plant import (
    ERR_CHANNELS,
    ERR_CHECKSUM,
    ERR_MALFORMED,
    ERR_RANGE,
    ERR_SEQUENCE,
    ERR_UNKNOWN,
    ERR_VERSION,
    STATUS_FAULT,
    STATUS_WATCHDOG,
    BoardError,
    DeviceLost,
    FrameError,
    HandshakeError,
    PlantTimeout,
    ReplyFilter,
    SerialCounters,
    SerialPlant,
    checksum,
    decode,
    encode,
    parse_hello,
    parse_int,
    parse_seq,
    seq_newer,
)
from nfqdrive.plants.sim_board import (
    IMPOSSIBLE_WIRE,
    BoardFaults,
    BoardThread,
    SimBoard,
    open_pty,
)
from nfqdrive.runtime import LoopConfig, run_loop

T = 0.2  # generous reply timeout: tests must not depend on the machine being quiet


# ----------------------------------------------------------------------------- framing
def test_frames_round_trip_with_nmea_checksum():
    frame = encode("SET", 7, -10000, 0, 2500)
    body = b"NFQ1,SET,7,-10000,0,2500"
    assert frame == b"$" + body + b"*%02X\n" % functools.reduce(lambda a, b: a ^ b, body)
    assert checksum(b"NFQ1,HELLO,1") == functools.reduce(lambda a, b: a ^ b, b"NFQ1,HELLO,1")
    assert decode(frame) == ["SET", "7", "-10000", "0", "2500"]
    assert decode(frame.rstrip(b"\n") + b"\r\n") == ["SET", "7", "-10000", "0", "2500"]
    assert decode(frame.replace(frame[-3:-1], frame[-3:-1].lower())) == decode(frame)


@pytest.mark.parametrize(
    ("line", "code"),
    [
        (b"NFQ1,HELLO,1*00", ERR_MALFORMED),  # no $
        (b"$NFQ1,HELLO,1", ERR_MALFORMED),  # no checksum
        (b"$NFQ1,HELLO,1*ZZ", ERR_MALFORMED),
        (encode("HELLO", 1)[:-3] + b"00", ERR_CHECKSUM),
        (encode("HELLO", 1).replace(b"HELLO", b"HELLP"), ERR_CHECKSUM),  # one flipped byte
        (b"$" + b"NFQ2,HELLO,1" + b"*%02X" % checksum(b"NFQ2,HELLO,1"), ERR_VERSION),
        (b"$" + b"X,HELLO,1" + b"*%02X" % checksum(b"X,HELLO,1"), ERR_MALFORMED),
        (b"$" + b"NFQ1,HELLO" + b"*%02X" % checksum(b"NFQ1,HELLO"), ERR_MALFORMED),
        (b"$" + b"A" * 600 + b"*00", ERR_MALFORMED),
    ],
)
def test_bad_frames_are_rejected_with_the_protocol_error_code(line, code):
    with pytest.raises(FrameError) as info:
        decode(line)
    assert info.value.code == code


# ----------------------------------------------------------------------------- board engine
def reply(board: SimBoard, kind: str, *fields) -> list[str]:
    out = board.handle(encode(kind, *fields))
    assert out is not None and out.endswith(b"\n")
    return decode(out)


def test_number_syntax_is_strict_on_both_sides():
    assert parse_int("-10000") == -10000 and parse_int("0") == 0 and parse_int("007") == 7
    for bad in ("+100", "", "-", "1.5", " 5", "5 ", "1234567890", "0x10", "--1"):
        with pytest.raises(FrameError):
            parse_int(bad)
    assert parse_seq("0") == 0 and parse_seq("65535") == 65535
    for bad in ("+100", "-5", "-1", "65536", "100000", "", "1e3"):
        with pytest.raises(FrameError, match="0..65535"):
            parse_seq(bad)
    assert parse_seq("-1", allow_unknown=True) == -1  # ERR to an unreadable frame only
    assert seq_newer(1, 0) and seq_newer(0, 65535) and seq_newer(32767, 0)
    assert not seq_newer(5, 5) and not seq_newer(4, 5) and not seq_newer(32768, 0)


def test_board_answers_every_request_type():
    board = SimBoard(n_motors=2, seed=0)
    limits = MotorParams().reading_limits()
    assert reply(board, "HELLO", 1) == [
        "HELLO", "1", "1", "2", "33000", "100", "nfqdrive-sim-board loads=air+air",
        str(round(limits.speed * 1000)), str(round(limits.current * 1000))]
    rd = reply(board, "SET", 2, 5000, -5000)
    assert rd[:3] == ["RD", "2", "0"] and len(rd) == 3 + 4
    np.testing.assert_array_equal(board.output, [0.5, -0.5])
    assert reply(board, "READ", 3) == ["RD", "3", *rd[2:]]  # the same reading, not stepped
    assert reply(board, "STOP", 4) == ["OK", "4"] and not board.output.any()
    assert reply(board, "SET", 5, 1)[:3] == ["ERR", "5", str(ERR_CHANNELS)]
    assert reply(board, "SET", 6, 10001, 0)[:3] == ["ERR", "6", str(ERR_RANGE)]
    assert reply(board, "SET", 7, "1.5", 0)[:3] == ["ERR", "7", str(ERR_MALFORMED)]
    assert reply(board, "SET", 8, "+100", 0)[:3] == ["ERR", "8", str(ERR_MALFORMED)]
    assert reply(board, "FLY", 9)[:3] == ["ERR", "9", str(ERR_UNKNOWN)]
    assert reply(board, "STOP", 10, 0)[:3] == ["ERR", "10", str(ERR_MALFORMED)]
    bad = decode(board.handle(encode("SET", 11, 0, 0)[:-3] + b"00"))
    assert bad[:3] == ["ERR", "-1", str(ERR_CHECKSUM)]
    for seq in ("+12", "-12", "65536"):
        assert reply(board, "SET", seq, 0, 0)[:3] == ["ERR", "-1", str(ERR_MALFORMED)]
    assert board.sets == 1  # only the valid SET moved the motors
    c = board.counters
    assert c.frames == 14 and c.refused == 10
    assert c.frames == c.hellos + c.sets + c.reads + c.stops + c.refused


def test_board_refuses_sets_out_of_order_within_a_session():
    board = SimBoard(seed=0)
    assert reply(board, "HELLO", 100)[0] == "HELLO"
    assert reply(board, "SET", 101, 1000)[0] == "RD"
    assert reply(board, "SET", 101, 2000)[:3] == ["ERR", "101", str(ERR_SEQUENCE)]  # replay
    assert reply(board, "SET", 50, 2000)[:3] == ["ERR", "50", str(ERR_SEQUENCE)]  # older
    assert board.output[0] == 0.1  # refused SETs leave the outputs unchanged
    assert reply(board, "STOP", 7) == ["OK", "7"]  # stopping is always allowed
    assert not board.output.any()
    assert reply(board, "SET", 103, 3000)[0] == "RD"  # gaps are fine: the host resends
    assert reply(board, "SET", 40000, 3000)[:3] == ["ERR", "40000", str(ERR_SEQUENCE)]
    assert reply(board, "HELLO", 40000)[0] == "HELLO"  # a new session starts anywhere
    assert reply(board, "SET", 40001, 4000)[0] == "RD"
    assert reply(board, "SET", 0, 4000)[0] == "RD"  # 0 is 25535 after 40001: newer
    assert board.sets == 4 and board.counters.rejected == {ERR_SEQUENCE: 3}
    # boards from before the session check accept any order (hosts must cope with both)
    legacy = SimBoard(seed=0, legacy=True)
    reply(legacy, "HELLO", 100)
    assert reply(legacy, "SET", 5, 1000)[0] == "RD"
    assert reply(legacy, "READ", 6)[:3] == ["ERR", "6", str(ERR_UNKNOWN)]
    assert len(reply(legacy, "HELLO", 7)) == 7  # no limit fields


def test_hello_reply_limits_are_optional():
    old = parse_hello(["HELLO", "1", "1", "3", "33000", "100", "old-board"])
    assert old.reading_limits is None and old.name == "old-board"
    new = parse_hello(["HELLO", "1", "1", "3", "33000", "100", "b", "150000", "12500", "x"])
    assert new.reading_limits == ReadingLimits(speed=150.0, current=12.5)
    half = parse_hello(["HELLO", "1", "1", "3", "33000", "100", "b", "0", "12500"])
    assert half.max_speed is None and half.reading_limits == ReadingLimits(current=12.5)
    with pytest.raises(FrameError, match="no current limit"):
        parse_hello(["HELLO", "1", "1", "3", "33000", "100", "b", "150000"])
    with pytest.raises(FrameError):
        parse_hello(["HELLO", "1", "1", "3", "33000", "100", "b", "-150000", "12500"])


def test_board_is_lock_step_and_reproducible_from_its_seed():
    a, b = SimBoard(seed=3), SimBoard(seed=3)
    motor = DCMotor(n_motors=1)
    motor.reset(seed=3)
    for k in range(20):
        u = 2000 + 300 * k
        ra, rb = reply(a, "SET", k, u), reply(b, "SET", k, u)
        assert ra == rb
        expected = motor.step(np.array([u / 10000]))
        assert int(ra[3]) == round(expected.speed[0] * 1000)
        assert int(ra[4]) == round(expected.current[0] * 1000)


@pytest.mark.parametrize("latency", [1, 4])
def test_board_latency_delays_each_set_by_exactly_n_cycles(latency):
    """``sim-board --latency N``: the RD to SET k reflects the input of SET k - N (the board
    applies each SET from one buffer; the motor must not see later inputs through it)."""
    board = SimBoard(seed=2, latency_cycles=latency)
    ref = DCMotor(n_motors=1)
    ref.reset(seed=2)
    wire = [round(10000 * u) for u in np.random.default_rng(3).uniform(-1, 1, 30)]
    delayed = [0] * latency + wire[:-latency]
    for k, (u, u_late) in enumerate(zip(wire, delayed, strict=True)):
        got = reply(board, "SET", k + 1, u)
        want = ref.step(np.array([u_late / 10000]))
        assert int(got[3]) == round(want.speed[0] * 1000), k
        assert int(got[4]) == round(want.current[0] * 1000), k


def test_board_watchdog_zeroes_outputs_and_reports_it():
    now = [0.0]
    trace = io.StringIO()
    board = SimBoard(seed=0, watchdog=0.1, clock=lambda: now[0], trace=trace)
    reply(board, "SET", 1, 5000)
    now[0] = 0.05
    board.tick()
    assert board.output[0] == 0.5
    now[0] = 0.2
    board.tick()
    assert board.output[0] == 0.0 and "WATCHDOG" in trace.getvalue()
    assert int(reply(board, "SET", 2, 5000)[2]) & STATUS_WATCHDOG
    assert int(reply(board, "SET", 3, 5000)[2]) == 0


# ----------------------------------------------------------------------------- client
def test_a_board_simulating_another_drive_names_it_and_the_host_has_its_model():
    from nfqdrive.plants.motors import load_motor

    pololu = load_motor("pololu-37d-30").params
    with BoardThread(SimBoard(load="nominal", seed=1, params=pololu,
                              motor="pololu-37d-30")) as bt:
        plant = SerialPlant(bt.path, timeout=T)
        assert plant.board.name == "nfqdrive-sim-board loads=nominal motor=pololu-37d-30"
        assert plant.drive_models() == DCMotor(pololu, load="nominal").drive_models()
        got, want = plant.step([0.5]), DCMotor(pololu, load="nominal")
        want.reset(seed=1)
        np.testing.assert_allclose(got.speed, want.step([0.5]).speed, atol=6e-4)
        plant.close()
    # a drive the host could only guess at: no loads named, so no (wrong) Tribot model
    with BoardThread(SimBoard(load="nominal", seed=1, params=pololu)) as bt:
        plant = SerialPlant(bt.path, timeout=T)
        assert plant.board.name == "nfqdrive-sim-board" and plant.drive_models() is None
        plant.close()


def test_serial_plant_round_trip_matches_the_simulator():
    with BoardThread(SimBoard(n_motors=2, load=["air", "floor"], seed=5)) as bt:
        plant = SerialPlant(bt.path, timeout=T)
        assert isinstance(plant, Plant)
        assert plant.n_motors == 2
        assert plant.board.name == "nfqdrive-sim-board loads=air+floor"
        # the simulator names its loads: the host has the drives' model (for the bound)
        assert plant.drive_models() == DCMotor(n_motors=2, load=["air", "floor"]).drive_models()
        assert plant.board.cycle_time == pytest.approx(0.033)
        first = plant.reset(seed=123)  # the seed is ignored: real hardware has none
        motor = DCMotor(n_motors=2, load=["air", "floor"])
        expected = motor.reset(seed=5)
        # the first reading is the board's reset reading: READ did not step the motors
        np.testing.assert_allclose(first.speed, expected.speed, atol=6e-4)
        np.testing.assert_allclose(first.current, expected.current, atol=6e-4)
        assert bt.board.sets == 0 and plant.supports_read
        declared, own = declared_limits(plant), MotorParams().reading_limits()
        assert declared == plant.reading_limits  # from HELLO, in mrad/s and mA
        assert declared.speed == pytest.approx(own.speed, abs=1e-3)
        assert declared.current == pytest.approx(own.current, abs=1e-3)
        for k in range(30):
            u = np.array([0.6, -0.4]) * min(1.0, k / 10)
            got, want = plant.step(u), motor.step(u)
            np.testing.assert_allclose(got.speed, want.speed, atol=6e-4)
            np.testing.assert_allclose(got.current, want.current, atol=6e-4)
        plant.step([1.7, -3.0])  # clipped, counted
        assert plant.counters.clipped_inputs == 2
        np.testing.assert_array_equal(bt.board.output, [1.0, -1.0])
        assert not plant.counters.problems().keys() - {"clipped_inputs"}
        with pytest.raises(ValueError, match="finite"):
            plant.step([np.nan, 0.0])
        plant.close()
        assert not bt.board.output.any()  # close() stopped the motors


def test_a_run_over_the_serial_link_sees_the_in_process_readings_for_the_same_seed():
    """reset() reads without stepping, so the simulated board's readings over the link are
    the in-process DCMotor's for the same seed, cycle for cycle, up to the wire's resolution
    (1 mrad/s, 1 mA). The inputs are on the wire's grid (1/10000), so both motors get the
    same u."""
    inputs = np.round(np.random.default_rng(8).uniform(-1, 1, (60, 2)), 4)

    def policy_for():
        calls = []

        def policy(reading, target):
            calls.append(1)
            return inputs[len(calls) - 1]

        return policy

    config = LoopConfig(paced=False)
    local = run_loop(DCMotor(n_motors=2, load=["air", "heavy"]), policy_for(), 0.0, cycles=60,
                     config=config, seed=7)
    with BoardThread(SimBoard(n_motors=2, load=["air", "heavy"], seed=7)) as bt:
        plant = SerialPlant(bt.path, timeout=T)
        remote = run_loop(plant, policy_for(), 0.0, cycles=60, config=config)
        plant.close()
    assert local.ok and remote.ok
    np.testing.assert_array_equal(local.u, remote.u)
    np.testing.assert_allclose(remote.speed, local.speed, rtol=0, atol=5e-4)
    np.testing.assert_allclose(remote.current, local.current, rtol=0, atol=5e-4)
    np.testing.assert_allclose(remote.final_reading.speed, local.final_reading.speed, atol=5e-4)


def test_channel_count_mismatch_and_silent_port_fail_the_handshake():
    with BoardThread(SimBoard(n_motors=2)) as bt:
        with pytest.raises(HandshakeError, match="2 channel"):
            SerialPlant(bt.path, n_motors=3, timeout=T)
    master, slave, path = open_pty()
    try:
        with pytest.raises(HandshakeError, match="no HELLO reply"):
            SerialPlant(path, timeout=0.05, connect_timeout=0.2)
    finally:
        os.close(master)
        os.close(slave)


def test_a_missing_reply_raises_a_timeout_and_stops_the_motor():
    trace = io.StringIO()
    with BoardThread(SimBoard(seed=0, faults=BoardFaults(drop_every=2), trace=trace)) as bt:
        plant = SerialPlant(bt.path, timeout=T)
        plant.reset()  # READ: no SET
        plant.step([0.5])  # SET 1
        with pytest.raises(PlantTimeout) as info:
            plant.step([0.5])  # SET 2: its reply is dropped
        assert isinstance(info.value, TimeoutError)  # what the runtime's watchdog catches
        assert plant.counters.timeouts == 1 and plant.last_problem
        deadline = time.monotonic() + 5
        while "STOP" not in trace.getvalue().splitlines()[-1] and time.monotonic() < deadline:
            time.sleep(0.01)
        assert trace.getvalue().splitlines()[-1].endswith("STOP")
        # the link recovers: the late OK of that STOP is expected, neither stale nor rogue
        assert plant.step([0.2]).speed.shape == (1,)
        assert plant.counters.stale == 0 and plant.counters.rogue == 0
        plant.close()


@pytest.mark.parametrize(("faults", "counter"), [
    (BoardFaults(corrupt_every=2), "checksum_errors"),
    (BoardFaults(garble_every=2), "malformed"),
])
def test_a_mangled_reply_is_recovered_by_read_without_stepping_again(faults, counter):
    board = SimBoard(seed=0, faults=faults)
    clean = SimBoard(seed=0)
    with BoardThread(board) as bt:
        plant = SerialPlant(bt.path, timeout=T)
        plant.reset()
        for k in range(6):  # every second RD arrives mangled
            got = plant.step([0.1 * k])
            want = reply(clean, "SET", k + 1, 1000 * k)
            assert [round(got.speed[0] * 1000), round(got.current[0] * 1000)] == [
                int(want[3]), int(want[4])]
        c = plant.counters
        assert getattr(c, counter) == 3 and c.rereads == 3 and c.timeouts == 0
        assert board.sets == 6 and board.counters.reads == 1 + 3  # reset's READ + 3 rereads
        plant.close()


class ScriptedBoard:
    """A pseudo-terminal answered by ``respond(fields) -> [bytes, ...]`` in a thread."""

    def __init__(self, respond: Callable[[list[str]], list[bytes]]) -> None:
        self.master, self.slave, self.path = open_pty()
        self.respond = respond
        self.received: list[list[str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        board = SimBoard()
        buf = b""
        while not self._stop.is_set():
            import select

            if not select.select([self.master], [], [], 0.02)[0]:
                continue
            buf += os.read(self.master, 4096)
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                fields = decode(line)
                self.received.append(fields)
                if fields[0] == "HELLO":
                    out = [board.handle(line)]
                else:
                    out = self.respond(fields)
                for chunk in out:
                    os.write(self.master, chunk)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        os.close(self.master)
        os.close(self.slave)


def rd(seq, status=0, speed=1000, current=500) -> bytes:
    return encode("RD", seq, status, speed, current)


def test_resend_after_the_board_saw_a_corrupted_frame():
    answers = iter([[encode("ERR", -1, ERR_CHECKSUM, "bad checksum")]])

    def respond(fields):
        if fields[0] == "SET":
            return next(answers, None) or [rd(fields[1])]
        return [encode("OK", fields[1])]

    board = ScriptedBoard(respond)
    try:
        plant = SerialPlant(board.path, timeout=T)
        reading = plant.step([0.1])
        assert reading.speed[0] == 1.0 and reading.current[0] == 0.5
        assert plant.counters.resends == 1 and plant.counters.board_errors == 1
        sets = [f for f in board.received if f[0] == "SET"]
        assert len(sets) == 2 and sets[0][2:] == sets[1][2:] == ["1000"]
    finally:
        board.close()


def test_stale_replies_and_line_noise_are_skipped():
    sets: list[int] = []

    def respond(fields):
        if fields[0] != "SET":
            return [encode("OK", fields[1])]
        sets.append(int(fields[1]))
        if len(sets) == 1:
            return []  # the first SET is answered late, with the second
        return [b"\x00\xffnoise\n", rd(sets[0], speed=-1), b"$NFQ1,RD,",
                rd(sets[-1], speed=42000)]

    board = ScriptedBoard(respond)
    try:
        plant = SerialPlant(board.path, timeout=0.05)
        with pytest.raises(PlantTimeout):
            plant.step([0.0])
        assert plant.step([0.0]).speed[0] == 42.0
        c = plant.counters
        assert c.stale == 1 and c.malformed == 2 and c.timeouts == 1 and c.rogue == 0
    finally:
        board.close()


def test_frames_answering_no_request_of_this_host_are_counted_as_rogue():
    counters = SerialCounters()
    notes: list[str] = []
    link = ReplyFilter(counters, notes.append)
    hello, set_seq = link.request("HELLO"), link.request("SET")
    assert link.sort(encode("RD", 999, 0, 1, 2).rstrip(), {set_seq}).fields is None
    assert counters.rogue == 1 and "no request of this host" in notes[-1]
    assert link.sort(encode("RD", hello, 0, 1, 2).rstrip(), {set_seq}).fields is None
    assert counters.rogue == 2  # an RD does not answer a HELLO
    assert link.sort(encode("OK", set_seq).rstrip(), {set_seq}).fields is None
    assert counters.rogue == 3  # nor an OK a SET
    got = link.sort(encode("RD", set_seq, 0, 1, 2).rstrip(), {set_seq})
    assert got.fields == ["RD", str(set_seq), "0", "1", "2"] and got.seq == set_seq
    assert link.sort(encode("RD", set_seq, 0, 1, 2).rstrip(), ()).fields is None
    assert counters.rogue == 4  # answered already: a second answer is someone else's
    assert link.sort(encode("HELLO", hello, 1, 1, 33000, 100, "b").rstrip(), ()).seq == hello
    assert counters.stale == 1  # a late answer to a request it did send
    for frame in (b"$NFQ1,RD,+5,0,1,2*", b"$NFQ1,RD,-5,0,1,2*", b"$NFQ1,RD,70000,0,1,2*"):
        body = frame[1:-1]
        line = frame + b"%02X" % checksum(body)
        assert link.sort(line, {set_seq}).corrupt
    assert counters.malformed == 3 and counters.rogue == 4


def test_a_second_writer_is_refused_by_the_board_and_stops_the_run():
    trace = io.StringIO()
    with BoardThread(SimBoard(seed=0, trace=trace)) as bt:
        plant = SerialPlant(bt.path, timeout=T)
        plant.reset()
        for _ in range(5):
            plant.step([0.4])
        # another program writes a valid SET with a number from its own count
        fd = os.open(bt.path, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, encode("SET", plant.counters.requests + 50, 9000))
            time.sleep(0.1)
        finally:
            os.close(fd)
        with pytest.raises(BoardError, match="sequence"):
            plant.step([0.4])  # numbered before the intruder's: refused, run stops
        assert plant.counters.sequence_errors == 1
        deadline = time.monotonic() + 5
        while not trace.getvalue().endswith("STOP\n") and time.monotonic() < deadline:
            time.sleep(0.01)
        assert trace.getvalue().splitlines()[-1].endswith("STOP")
        assert not bt.board.output.any()
        plant.close()


def test_host_works_with_a_board_from_before_read_and_limits():
    with BoardThread(SimBoard(seed=5, legacy=True)) as bt:
        plant = SerialPlant(bt.path, timeout=T)
        assert plant.reading_limits is None and declared_limits(plant) is None
        first = plant.reset()  # READ refused (ERR 3): SET 0 instead, once and for all
        motor = DCMotor(n_motors=1)
        motor.reset(seed=5)
        np.testing.assert_allclose(first.speed, motor.step(np.zeros(1)).speed, atol=6e-4)
        assert plant.supports_read is False and bt.board.sets == 1
        plant.reset()
        assert bt.board.sets == 2 and bt.board.counters.rejected == {ERR_UNKNOWN: 1}
        plant.close()


def test_an_unconfirmed_stop_is_retried_then_raised():
    def respond(fields):
        return [rd(fields[1])] if fields[0] == "SET" else []  # never answers STOP

    board = ScriptedBoard(respond)
    try:
        plant = SerialPlant(board.path, timeout=0.05)
        with pytest.raises(PlantTimeout, match="no OK to 3 STOP"):
            plant.stop()
        assert [f[0] for f in board.received].count("STOP") == 3
        result = run_loop(plant, lambda r, t: np.array([0.2]), 0.0, cycles=3,
                          reading=plant.step([0.0]), config=LoopConfig(paced=False))
        assert result.stop_reason == "completed" and not result.stop_sent
        assert "no OK" in result.stop_error and not result.ok
    finally:
        board.close()


@pytest.mark.parametrize("case", ["range", "fault", "watchdog", "wrong-count"])
def test_board_errors_and_status_bits(case):
    def respond(fields):
        seq = fields[1]
        if fields[0] != "SET":
            return [encode("OK", seq)]
        return {
            "range": [encode("ERR", seq, ERR_RANGE, "u outside")],
            "fault": [rd(seq, status=STATUS_FAULT)],
            "watchdog": [rd(seq, status=STATUS_WATCHDOG)],
            "wrong-count": [encode("RD", seq, 0, 1, 2, 3, 4)],
        }[case]

    board = ScriptedBoard(respond)
    try:
        plant = SerialPlant(board.path, timeout=T)
        if case == "watchdog":
            plant.step([0.3])
            assert plant.counters.board_watchdog == 1
            return
        expected = PlantTimeout if case == "wrong-count" else BoardError
        with pytest.raises(expected):
            plant.step([0.3])
        time.sleep(0.05)
        assert board.received[-1][0] == "STOP"  # error paths leave the motor stopped
    finally:
        board.close()


def test_an_impossible_reading_from_the_board_stops_the_run_at_its_declared_limit():
    trace = io.StringIO()
    board = SimBoard(seed=0, faults=BoardFaults(impossible_every=8), trace=trace)
    with BoardThread(board) as bt:
        plant = SerialPlant(bt.path, timeout=T)
        result = run_loop(plant, lambda r, t: np.array([0.5]), 0.0, cycles=100,
                          config=LoopConfig(paced=False))
        assert result.stop_reason == "limit" and result.cycles == 8 and result.stop_sent
        assert result.final_reading.speed[0] == IMPOSSIBLE_WIRE / 1000
        assert "declared by the plant" in result.detail and "999999.000 rad/s" in result.detail
        assert trace.getvalue().splitlines()[-1].endswith("STOP")  # the motor got 0
        assert board.sets == 8  # no SET after the impossible reading
        plant.close()


# ----------------------------------------------------------------------------- sim-board process


def test_sim_board_process_serves_and_exits_cleanly_on_sigterm():
    proc, path = start_board("--motors", "3", "--load", "floor", "--seed", "1")
    try:
        with SerialPlant(path, timeout=T) as plant:
            assert plant.n_motors == 3
            plant.reset()
            for _ in range(5):
                reading = plant.step([0.5, 0.0, -0.5])
            assert reading.speed[0] > 0 > reading.speed[2]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert "stopped after" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_vanished_device_ends_the_loop_with_a_report_not_a_crash():
    proc, path = start_board()
    try:
        plant = SerialPlant(path, timeout=T)
        plant.reset()
        killed = []

        def policy(reading, target):
            if len(killed) == 0 and plant.counters.requests > 10:
                proc.kill()
                proc.wait()
                killed.append(True)
            return np.array([0.3])

        result = run_loop(plant, policy, 0.0, cycles=200, reading=plant.step([0.0]),
                          config=LoopConfig(max_consecutive_watchdog=3))
        assert killed
        assert result.stop_reason == "plant error" and isinstance(result.error, DeviceLost)
        assert plant.counters.device_lost >= 1
        assert not result.stop_sent and result.stop_error  # nobody left to receive it
        with pytest.raises(DeviceLost):
            plant.step([0.0])
        plant.close()  # closing a vanished device does not raise
    finally:
        if proc.poll() is None:
            proc.kill()


# ----------------------------------------------------------------------------- firmware sketch
ARDUINO_SHIM = r"""
// Host shim: runs an Arduino sketch as a process whose Serial is a pseudo-terminal.
#pragma once
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fcntl.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>
#define PI 3.14159265358979f
#define HIGH 1
#define LOW 0
#define OUTPUT 1
#define INPUT_PULLUP 2
#define RISING 3
#define A0 14
#define digitalPinToInterrupt(p) (p)
static int shim_fd = -1;
static int shim_pwm[64];
inline void noInterrupts() {}
inline void interrupts() {}
inline void pinMode(int, int) {}
inline void digitalWrite(int, int) {}
inline int digitalRead(int) { return 0; }
inline int analogRead(int) { return 512; }
inline void analogWrite(int pin, int v) {
  if (shim_pwm[pin] != v) { shim_pwm[pin] = v; fprintf(stderr, "pwm %d %d\n", pin, v); }
}
inline void attachInterrupt(int, void (*)(), int) {}
inline uint32_t micros() {
  timespec t; clock_gettime(CLOCK_MONOTONIC, &t);
  return (uint32_t)(t.tv_sec * 1000000ull + t.tv_nsec / 1000);
}
inline uint32_t millis() { return micros() / 1000; }
struct ShimSerial {
  int peeked = -1;
  void begin(long) {}
  int available() {
    if (peeked >= 0) return 1;
    unsigned char c;
    if (::read(shim_fd, &c, 1) == 1) { peeked = c; return 1; }
    return 0;
  }
  int read() { int c = peeked; peeked = -1; return c; }
  size_t write(char c) { return ::write(shim_fd, &c, 1); }
  size_t write(const char *s) { return ::write(shim_fd, s, strlen(s)); }
};
static ShimSerial Serial;
void setup();
void loop();
int main() {
  shim_fd = posix_openpt(O_RDWR | O_NOCTTY);
  grantpt(shim_fd); unlockpt(shim_fd);
  const char *path = ptsname(shim_fd);
  int slave = open(path, O_RDWR | O_NOCTTY);
  termios tio; tcgetattr(slave, &tio); cfmakeraw(&tio); tcsetattr(slave, TCSANOW, &tio);
  fcntl(shim_fd, F_SETFL, O_NONBLOCK);
  printf("%s\n", path); fflush(stdout);
  setup();
  for (;;) { loop(); usleep(100); }
}
"""


def raw_exchange(path: str, frame: bytes) -> list[str]:
    import select
    import tty

    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        tty.setraw(fd)
        os.write(fd, frame)
        buf = b""
        deadline = time.monotonic() + 5
        while b"\n" not in buf and time.monotonic() < deadline:
            if select.select([fd], [], [], 0.1)[0]:
                buf += os.read(fd, 256)
        return decode(buf.split(b"\n")[0])
    finally:
        os.close(fd)


def test_the_example_firmware_sketch_speaks_the_protocol(tmp_path):
    """docs/firmware-sketch.ino compiled for the host (Arduino API shimmed, Serial = a pty)
    must satisfy SerialPlant and answer errors as documented."""
    import shutil
    from pathlib import Path

    cxx = shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        pytest.skip("no C++ compiler to build the firmware sketch for the host")
    sketch = Path(__file__).resolve().parents[1] / "docs" / "firmware-sketch.ino"
    (tmp_path / "Arduino.h").write_text(ARDUINO_SHIM)
    exe = tmp_path / "board"
    subprocess.run([cxx, "-std=c++17", "-O1", "-Wall", "-Werror", f"-I{tmp_path}", "-x", "c++",
                    str(sketch), "-o", str(exe)], check=True, capture_output=True, timeout=120)
    proc = subprocess.Popen([str(exe)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        path = proc.stdout.readline().strip()
        with SerialPlant(path, timeout=T) as plant:
            assert plant.n_motors == 1 and plant.board.name == "arduino-nfq1"
            assert plant.board.watchdog == pytest.approx(0.1)
            assert plant.reading_limits == ReadingLimits(speed=186.162, current=13.0)
            reading = plant.reset()
            assert reading.speed[0] == 0.0 and reading.current[0] == 0.0
            assert plant.supports_read  # READ, not SET 0: no PWM write below
            plant.step([0.5])
            time.sleep(0.3)  # silent host: the board's watchdog must zero the output
            plant.step([0.2])
            assert plant.counters.board_watchdog == 1
            assert not plant.counters.problems().keys() - {"board_watchdog"}
        assert raw_exchange(path, encode("SET", 9, 1, 2))[:3] == ["ERR", "9", str(ERR_CHANNELS)]
        assert raw_exchange(path, encode("SET", 9, 20000))[:3] == ["ERR", "9", str(ERR_RANGE)]
        assert raw_exchange(path, encode("FLY", 9))[:3] == ["ERR", "9", str(ERR_UNKNOWN)]
        assert raw_exchange(path, encode("SET", 9, 0)[:-3] + b"00\n")[:3] == [
            "ERR", "-1", str(ERR_CHECKSUM)]
        nfq2 = b"NFQ2,HELLO,9"
        assert raw_exchange(path, b"$%s*%02X\n" % (nfq2, checksum(nfq2)))[:3] == [
            "ERR", "-1", str(ERR_VERSION)]
        assert raw_exchange(path, b"junk$" + encode("STOP", 9)) == ["OK", "9"]
        assert raw_exchange(path, encode("SET", "+10", 0))[:3] == ["ERR", "-1", str(ERR_MALFORMED)]
        assert raw_exchange(path, encode("SET", 70000, 0))[:3] == ["ERR", "-1", str(ERR_MALFORMED)]
        assert raw_exchange(path, encode("SET", 10, "+5"))[:3] == ["ERR", "10", str(ERR_MALFORMED)]
        assert raw_exchange(path, encode("READ", 10))[:2] == ["RD", "10"]
        assert raw_exchange(path, encode("SET", 11, 0))[:2] == ["RD", "11"]
        assert raw_exchange(path, encode("SET", 11, 0))[:3] == ["ERR", "11", str(ERR_SEQUENCE)]
        assert raw_exchange(path, encode("STOP", 3)) == ["OK", "3"]  # STOP is never refused
        assert raw_exchange(path, encode("STOP", 3, 1))[:3] == ["ERR", "3", str(ERR_MALFORMED)]
    finally:
        proc.kill()
        err = proc.communicate(timeout=10)[1]
    # PWM of 0.5 (127/255), zeroed by the watchdog, 0.2 (51), zeroed by close()'s STOP
    assert err.split("\n")[:4] == ["pwm 9 127", "pwm 9 0", "pwm 9 51", "pwm 9 0"]
