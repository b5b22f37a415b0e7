"""simulate bounds the online QP's size (N m <= MAX_QP_VARIABLES): bounded time per step."""
from __future__ import annotations

import pytest

from lpvcert.cli import main
from lpvcert.cli.options import MAX_QP_VARIABLES


@pytest.mark.parametrize("argv, variables", [
    (["examples/example_3_2.toml", "--no-terminal-constraint", "--x0", "0.01", "0.01", "--horizon", "1500", "--steps", "1"], 1500),
    (["examples/robot_velocity.toml", "--horizon", "501", "--steps", "1"], 1002),
    (["examples/adip_offset_free.toml", "--no-terminal-constraint", "--x0", "0.1", "0", "0", "0", "--horizon",
      "1001", "--steps", "1"], 1001),                                   # the offset-free path
])
def test_an_online_qp_beyond_the_limit_is_refused_in_one_line(argv, variables, capsys):
    assert variables > MAX_QP_VARIABLES
    assert main(["simulate"] + argv) == 2
    err = [e for e in capsys.readouterr().err.strip().splitlines() if e.startswith("lpvcert simulate:")]
    assert len(err) == 1 and f"online QP of {variables} variables" in err[0] and "MAX_QP_VARIABLES" in err[0]


def test_the_limit_itself_is_accepted(tmp_path, capsys):
    """N m = MAX_QP_VARIABLES passes the size check (the run starts; 0 steps)."""
    out = tmp_path / "r.json"
    code = main(["simulate", "examples/example_3_2.toml", "--no-terminal-constraint", "--x0", "0.01", "0.01", "--horizon",
                 str(MAX_QP_VARIABLES), "--steps", "0", "--kernel", "numpy", "--out", str(out)])
    assert "MAX_QP_VARIABLES" not in capsys.readouterr().err
    assert code in (0, 1)
