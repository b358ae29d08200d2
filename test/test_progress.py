"""avic_ros.progress: the run's progress line and the command line's plain lines in a log."""
import io

from avic_ros.progress import Progress, process_age_s, run_line


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_run_line_says_the_time_reached_of_the_total_and_the_real_time_factor():
    assert run_line(1.0, 3.0, 4.0) == "simulated 1.000 / 3.000 s (33 %), 0.25x real time"
    assert run_line(2.5, None, 0.5) == "simulated 2.500 s, 5.00x real time"
    # a wall-clock run (free-run hardware) has no real-time factor
    assert run_line(1.0, 3.0, 1.01, paced=False) == "ran 1.000 / 3.000 s (33 %)"


def test_in_a_log_a_line_a_second_after_the_delay_and_the_last_one_at_close():
    clock, out = FakeClock(), io.StringIO()
    with Progress("flat/avic/dls", 3.0, unit="s", stream=out, delay_s=1.0, clock=clock,
                  line=lambda n, wall: run_line(n, 3.0, wall)) as bar:
        for _ in range(30):        # an update every 0.25 s of wall time, 0.1 s simulated each
            clock.t += 0.25
            bar.update(0.1)
    lines = out.getvalue().splitlines()
    # 7.5 s: lines at 1.0, 2.0, ... 7.0 s (one a second from the delay on), then the last at close
    assert len(lines) == 8, lines
    assert lines[0] == "flat/avic/dls: simulated 0.400 / 3.000 s (13 %), 0.40x real time"
    assert lines[-1] == "flat/avic/dls: simulated 3.000 / 3.000 s (100 %), 0.40x real time"


def test_a_short_run_says_only_its_last_line_and_a_disabled_one_nothing():
    clock, out = FakeClock(), io.StringIO()
    with Progress("sweep", 4, unit="points", stream=out, delay_s=1.0, clock=clock) as bar:
        bar.update(4)
    assert out.getvalue() == "sweep: 4 / 4 points (100 %), 0 s\n"
    out = io.StringIO()
    with Progress("sweep", 4, unit="points", stream=out, enabled=False, clock=clock) as bar:
        clock.t += 10
        bar.update(4)
    assert out.getvalue() == ""


def test_the_process_age_is_known_on_linux():
    age = process_age_s()
    assert age is not None and age > 0


def test_a_heartbeat_says_the_count_while_the_caller_waits():
    """A sweep waits for its points between updates: its own thread says the count meanwhile."""
    import threading

    out, said = io.StringIO(), threading.Event()

    class Stream(io.StringIO):
        def write(self, text):
            out.write(text)
            said.set()
            return len(text)

    bar = Progress("sweep", 12, unit="points", stream=Stream(), interval_s=0.01, heartbeat=True)
    bar.set(3)
    said.clear()
    assert said.wait(60)      # no update since: the heartbeat's line
    bar.close()
    assert out.getvalue().splitlines()[-1].startswith("sweep: 3 / 12 points (25 %), ")


def test_a_phase_says_what_it_does_and_that_it_still_does():
    import threading

    from avic_ros.progress import phase

    out, lines = io.StringIO(), threading.Semaphore(0)

    class Stream(io.StringIO):
        def write(self, text):
            out.write(text)
            if text.endswith("\n"):
                lines.release()
            return len(text)

    with phase("avic analyze", "drawing the figures into runs/x", stream=Stream(), interval_s=0.01):
        assert lines.acquire(timeout=60) and lines.acquire(timeout=60)   # the first line, then a heartbeat
    said = out.getvalue().splitlines()
    assert said[0] == "avic analyze: drawing the figures into runs/x"
    assert said[1].startswith("avic analyze: drawing the figures into runs/x, ") and said[1].endswith(" s")
