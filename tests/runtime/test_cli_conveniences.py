"""Command-line conveniences: `config show --docs` prints every bound it has (no `None`), a file
with several errors reports them all, and long steps print progress."""
import io
import time

from runtime.cli import main
from runtime.progress import Progress


def test_config_show_docs_prints_no_none(capsys):
    assert main(["config", "show", "--docs"]) == 0
    out = capsys.readouterr().out
    assert "None" not in out
    assert "# terrain random seed. at least 0. Default 0." in out
    assert "range 50.0 .. 2000.0" in out


def test_a_file_with_three_errors_reports_all_three(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text("[loop]\nrate_hz = -5\nbogus = 1\n[camera]\nmin_range_m = 'x'\n")
    assert main(["config", "check", str(p)]) == 2
    err = capsys.readouterr().err
    assert "3 errors" in err and "rate_hz" in err and "bogus" in err and "min_range_m" in err
    assert len(err.strip().splitlines()) == 1


def test_progress_speaks_during_a_long_step_and_stays_quiet_on_a_short_one():
    out = io.StringIO()
    with Progress("step", every_s=0.05, stream=out) as p:
        time.sleep(0.28)
    lines = out.getvalue().splitlines()
    assert 4 <= p.lines == len(lines) <= 7
    assert lines[0].startswith("step: ") and lines[-1].startswith("step: done in 0.")
    quiet = io.StringIO()
    with Progress("step", every_s=1.0, stream=quiet):
        pass
    assert quiet.getvalue() == ""
