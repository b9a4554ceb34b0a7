"""Progress and log lines (jaxsph.logs): the ETA of a run that stops early is shown against its expected end,
log files get every line, and a quiet run prints nothing."""

import io as _io
import logging

from jaxsph.logs import Progress, log_to, logger


def test_eta_is_against_the_expected_end_then_t_max(monkeypatch):
    clock = iter([0.0, 10.0, 20.0])
    monkeypatch.setattr("jaxsph.logs.time.perf_counter", lambda: next(clock))
    out = _io.StringIO()
    p = Progress(0.0, 36.0, stream=out, expected_end=1.0)  # the seed: t_max 36 s, settles near 1 s
    p(0.5, 100, 1e-3, 3)  # half of the expected end in 10 s: 10 s to go (not 710 s to t_max)
    line = out.getvalue().splitlines()[-1]
    assert "50.0 % to the expected end t = 1 s" in line and "ETA 10 s" in line, line
    p(2.0, 400, 1e-3, 9)  # past the expected end: against t_max
    line = out.getvalue().splitlines()[-1]
    assert "to t_max" in line and "5.6 %" in line, line


def test_log_file_gets_every_line_and_quiet_prints_nothing(tmp_path, capsys):
    path = tmp_path / "run.log"
    with log_to(str(path), echo=False):
        logger.info("hello")
        Progress(0.0, 1.0, enabled=False)(0.5, 1, 0.1, 0)
    assert capsys.readouterr().err == ""
    text = path.read_text()
    assert "hello" in text and "step      1" in text
    with log_to(str(path), echo=True):
        logger.info("loud")
    assert "loud" in capsys.readouterr().err
    assert not any(isinstance(h, logging.FileHandler) for h in logger.handlers)  # handlers removed after the block
