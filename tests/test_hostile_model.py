"""Hostile model files (issue 11) and admissible sets that exclude the equilibrium (issue 10.6).

Every case either loads or raises one ModelError line naming the file and the field, within a
bounded time: the hang cases run under a SIGALRM guard so that a regression fails instead of
hanging the suite (nothing here asserts a wall-clock time).
"""
import builtins
import contextlib
import copy
import signal
import tomllib

import numpy as np
import pytest
import sympy as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import lpvcert.model as lm
from lpvcert.model import ModelError, ResourceLimit, load_model, model_from_dict, parse_expression
from lpvcert.model import expr as E
from lpvcert.params import (MAX_BASIS_SIZE, MAX_GRID_PER_AXIS, MAX_GRID_POINTS, MAX_RATE_PAIRS, Basis, Box,
                            grid, rate_pairs)

from conftest import EXAMPLES


class Hang(Exception):
    pass


@contextlib.contextmanager
def bounded(seconds):
    """Fail (instead of hanging) when the body runs longer than ``seconds``."""
    def handler(signum, frame):
        raise Hang(f"still running after {seconds} s")
    old = signal.signal(signal.SIGALRM, handler)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def ex32():
    with open(EXAMPLES / "example_3_2.toml", "rb") as fh:
        return tomllib.load(fh)


def robot():
    with open(EXAMPLES / "robot_io.toml", "rb") as fh:
        return tomllib.load(fh)


def refused(spec, source="ex.toml", seconds=10):
    with bounded(seconds), pytest.raises(ModelError) as info:
        model_from_dict(spec, source=source)
    e = info.value
    assert "\n" not in str(e) and len(str(e)) < 400, str(e)
    assert str(e).startswith(f"{source}: "), str(e)
    return e


# ------------------------------------------------------------------ hangs (issue 11, part 1)
def test_power_tower_in_a_definition_is_refused_before_evaluation():
    s = ex32()
    s["definitions"]["zz"] = "10**10**10"
    s["matrices"]["A"][0][0] = "a11 + 1e-30*zz"
    e = refused(s, seconds=2)
    assert isinstance(e, ResourceLimit)
    assert e.field == "definitions.zz"
    assert e.value == 10 ** 10 and e.limit == E.MAX_EXPONENT
    assert str(e) == ("ex.toml: definitions.zz: '10**10**10': exponent '10000000000' exceeds the limit "
                      f"|p| <= {E.MAX_EXPONENT} (MAX_EXPONENT)")


def test_power_tower_in_a_certificate_basis_is_refused():
    with bounded(2), pytest.raises(ResourceLimit) as info:
        Basis.from_strings(["1", "10**10**10"], ["rho1", "rho2"])
    assert info.value.field == "basis[1]" and info.value.limit == E.MAX_EXPONENT


@pytest.mark.parametrize("text, limit_name", [
    ("(10**64)**64", "MAX_NUMBER_BITS"),     # 64 * 213 bits, computed only after the bound
    ("rho1**1000", "MAX_EXPONENT"),
    ("2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2**2"
     "**2**2**2**2**2**2**2**2**2**2**2", "MAX_NESTING"),
    ("1" + "0" * 400, "MAX_NUMBER_BITS"),
])
def test_number_and_power_limits(text, limit_name):
    with bounded(2), pytest.raises(ResourceLimit) as info:
        parse_expression(text, {"rho1": sp.Symbol("rho1")}, "f")
    assert info.value.limit_name == limit_name


def test_exponentially_growing_definitions_are_refused_by_the_expanded_size():
    # d_i = d_{i-1}*rho1 + d_{i-1}*rho2 doubles its tree: size s_i = 2 s_{i-1} + 5, s_0 = 1,
    # i.e. s_i = 6 * 2**i - 5; the first definition over MAX_EXPR_NODES is refused, named
    s = ex32()
    s["definitions"]["d0"] = "rho1"
    for i in range(1, 41):
        s["definitions"][f"d{i}"] = f"d{i - 1}*rho1 + d{i - 1}*rho2"
    s["matrices"]["A"][1][1] = "1e-30*d40"
    e = refused(s, seconds=5)
    first = next(i for i in range(41) if 6 * 2 ** i - 5 > E.MAX_EXPR_NODES)
    assert e.field == f"definitions.d{first}"
    assert e.value == 6 * 2 ** first - 5 and e.limit == E.MAX_EXPR_NODES


def test_total_size_of_a_matrix_is_bounded():
    s = ex32()
    s["definitions"]["d0"] = "rho1"
    for i in range(1, 11):
        s["definitions"][f"d{i}"] = f"d{i - 1}*rho1 + d{i - 1}*rho2"
    s["matrices"]["A"] = [["d10", "d10"], ["d10", "d10"]]     # 4 x (6 * 2**10 - 5) nodes
    e = refused(s)
    assert e.field == "matrices.A" and e.value == 4 * (6 * 2 ** 10 - 5) and e.limit == E.MAX_MATRIX_NODES


def test_3000_chained_definitions_resolve_in_linear_time():
    s = ex32()
    s["definitions"]["d0"] = "rho1"
    for i in range(1, 3001):                # listed in reverse: the order of the table is irrelevant
        s["definitions"][f"d{i}"] = f"d{i - 1} + rho2"
    s["definitions"] = dict(reversed(list(s["definitions"].items())))
    s["matrices"]["A"][1][1] = "d3000/3001"
    with bounded(30):
        m = model_from_dict(s, "ex.toml")
    # d3000 = rho1 + 3000 rho2
    rho = np.array([0.2, -0.1])
    assert m.A(rho)[1, 1] == pytest.approx((0.2 + 3000 * -0.1) / 3001, rel=1e-14)


def test_constant_definitions_sharing_subexpressions_are_evaluated_once():
    # constant d_i = sqrt(d_{i-1} + 2) * atan(d_{i-1}): sympy's automatic simplification asks
    # assumptions of constants through tree-walking evalf (exponential here); large constants
    # are collapsed to their value while building, so this loads, with the right number
    s = ex32()
    s["definitions"]["d0"] = "sqrt(2)"
    for i in range(1, 41):
        s["definitions"][f"d{i}"] = f"sqrt(d{i - 1} + 2)*atan(d{i - 1})"
    s["matrices"]["A"][1][1] = "d40/10"
    with bounded(20):
        m = model_from_dict(s, "ex.toml")
    d = np.sqrt(2.0)
    for _ in range(40):
        d = np.sqrt(d + 2) * np.arctan(d)
    assert m.A(np.zeros(2))[1, 1] == pytest.approx(d / 10, rel=1e-12)


def test_deep_definition_chain_is_refused_by_depth():
    # d_i = d_{i-1}*rho1 + 1 has depth 2 i + 1 (Add > Mul > previous)
    s = ex32()
    s["definitions"]["d0"] = "rho1"
    for i in range(1, 3001):
        s["definitions"][f"d{i}"] = f"d{i - 1}*rho1 + 1"
    e = refused(s, seconds=10)
    first = next(i for i in range(3001) if 2 * i + 1 > E.MAX_EXPR_DEPTH)
    assert e.field == f"definitions.d{first}" and e.value == 2 * first + 1


def test_too_many_definitions():
    s = ex32()
    s["definitions"] = {f"d{i}": "1" for i in range(E.MAX_DEFINITIONS + 1)}
    e = refused(s)
    assert e.field == "definitions" and e.value == E.MAX_DEFINITIONS + 1


# ------------------------------------------------------------------ tracebacks (issue 11, part 2)
def test_unreadable_file_is_one_line(tmp_path, monkeypatch):
    p = tmp_path / "m.toml"
    p.write_text((EXAMPLES / "example_3_2.toml").read_text())

    def deny(path, *a, **k):
        if str(path) == str(p):
            raise PermissionError(13, "Permission denied")
        return builtins.open(path, *a, **k)
    monkeypatch.setattr(lm, "open", deny, raising=False)
    with pytest.raises(ModelError) as info:
        load_model(p)
    assert str(info.value) == f"{p}: cannot read: permission denied"


def test_directory_and_missing_file(tmp_path):
    with pytest.raises(ModelError) as info:
        load_model(tmp_path)
    assert str(info.value) == f"{tmp_path}: cannot read: is a directory, not a model file"
    with pytest.raises(ModelError) as info:
        load_model(tmp_path / "none.toml")
    assert str(info.value) == f"{tmp_path / 'none.toml'}: cannot read: no such file"    # one prefix


def test_file_size_cap_is_checked_before_reading(tmp_path):
    p = tmp_path / "big.toml"
    p.write_bytes(b"# " + b"x" * lm.MAX_MODEL_FILE_BYTES + b"\n")
    with pytest.raises(ResourceLimit) as info:
        load_model(p)
    assert info.value.value == lm.MAX_MODEL_FILE_BYTES + 3 and info.value.limit == lm.MAX_MODEL_FILE_BYTES


def test_non_utf8_and_toml_syntax_errors_name_the_line(tmp_path):
    p = tmp_path / "a.toml"
    p.write_bytes(b'name = "m"\nstates = ["x"]\ndescription = "\xff"\n')
    with pytest.raises(ModelError) as info:
        load_model(p)
    assert info.value.field == "line 3" and "UTF-8" in info.value.problem
    p.write_text('name = "m"\nstates = ["x"\ninputs = ["u"]\n')
    with pytest.raises(ModelError) as info:
        load_model(p)
    assert info.value.field == "line 3" and info.value.problem.startswith("not valid TOML")
    p.write_text('name = "m"\nstates = [\n')
    with pytest.raises(ModelError) as info:
        load_model(p)
    assert info.value.field == "line 3" and "end of document" in info.value.problem


@pytest.mark.parametrize("text", ["rho2+" * 3000 + "rho2", "-" * 19990 + "rho2", "(" * 500 + "rho2" + ")" * 500])
def test_deep_text_gives_a_line_not_a_recursion_or_memory_error(text):
    s = ex32()
    s["matrices"]["A"][1][1] = text
    e = refused(s, seconds=5)
    assert isinstance(e, ResourceLimit) and e.field == "matrices.A[2][2]"


def test_long_sums_within_the_text_limit_still_load():
    s = ex32()
    s["matrices"]["A"][1][1] = "+".join(["rho2"] * 700) + "-" + "-".join(["rho2"] * 99)   # 601 rho2
    with bounded(10):
        m = model_from_dict(s, "ex.toml")
    assert m.A(np.array([0.0, 0.1]))[1, 1] == pytest.approx(60.1, rel=1e-13)


def test_toml_dates_in_name_and_description(tmp_path):
    src = (EXAMPLES / "example_3_2.toml").read_text()
    p = tmp_path / "d.toml"
    p.write_text(src.replace('name = "example-3.2"', 'name = "x"\ndescription = 1979-05-27'))
    with pytest.raises(ModelError) as info:
        load_model(p)
    assert str(info.value) == f"{p}: description: a TOML date/time is not allowed here (write a string or a number)"
    p.write_text(src.replace('name = "example-3.2"', "name = 1979-05-27T07:32:00Z"))
    with pytest.raises(ModelError) as info:
        load_model(p)
    assert info.value.field == "name"


@pytest.mark.parametrize("entry, problem", [
    ("sqrt(-1)", "complex"), ("log(-1)", "complex"), ("acos(2) + rho1", "not real"),
    ("(-2)**(1/3)", "not real"), ("exp(1000)", "not finite"), ("rho1/0", "division by zero"),
    ("0**-1", "division by zero"), ("1e999", "not finite"),
])
def test_complex_infinite_and_undefined_constants_are_refused(entry, problem):
    s = ex32()
    s["matrices"]["B"][1][0] = entry
    e = refused(s)
    assert e.field == "matrices.B[2][1]" and problem in e.problem


def test_division_by_zero_in_the_plant_is_refused_at_load():
    s = ex32()
    s["nonlinear"]["x2"] = "x1/0"
    e = refused(s)
    assert e.field == "nonlinear.x2" and "division by zero" in e.problem


# ------------------------------------------------------------------ clear messages
def test_echo_of_a_long_expression_is_truncated():
    s = ex32()
    s["matrices"]["A"][1][1] = "+".join(["rho1"] * 700) + "+nosuch"
    e = refused(s)
    assert e.field == "matrices.A[2][2]" and "unknown symbol 'nosuch'" in e.problem
    assert "..." in e.problem and len(str(e)) < 250


def test_cost_entry_division_by_zero_is_named():
    s = ex32()
    s["cost"]["R"] = [["1/0"]]
    e = refused(s)
    assert str(e) == ("ex.toml: cost.R[1][1]: '1/0' gives division by zero (complex infinity): entries must be "
                      "finite real numbers")


def test_synthesis_table_values_are_checked_by_field():
    s = ex32()
    s["synthesis"]["objective"] = {"a": 1}
    e = refused(s)
    assert e.field == "synthesis.objective"
    s = ex32()
    s["synthesis"]["grid"] = "many"
    assert refused(s).field == "synthesis.grid"


def test_one_prefix_per_message():
    s = ex32()
    s["matrices"]["A"][1][0] = "rho1 +* 2"
    e = refused(s)
    assert str(e) == "ex.toml: matrices.A[2][1]: cannot parse 'rho1 +* 2': invalid syntax"


# ------------------------------------------------------------------ equilibrium (issue 10, item 6)
def test_input_bounds_must_contain_the_equilibrium_input():
    s = ex32()
    s["input_bounds"]["u"] = [0.05, 0.1]
    e = refused(s)
    assert str(e).startswith("ex.toml: input_bounds.u: [0.05, 0.1] does not contain the equilibrium input 0")
    s["input_bounds"]["u"] = [-0.1, 0.0]            # 0 on the boundary: u_max = 0 (Remark 3.6)
    assert refused(s).field == "input_bounds.u"


def test_state_bounds_must_contain_the_origin():
    s = ex32()
    s["state_bounds"] = {"x2": [0.0, 0.3]}
    assert refused(s).field == "state_bounds.x2"
    s["state_bounds"] = {"x2": [-0.01, 0.3]}
    m = model_from_dict(s, "ex.toml")
    assert m.scheduled_state_bounds()[1] == pytest.approx(0.01)     # min(|lo|, |hi|), and rho2 = x2 gives 0.2


def test_scheduling_at_the_origin_must_lie_in_the_parameter_set():
    s = ex32()
    s["scheduling"]["rho1"] = "x1 + 0.25"
    e = refused(s)
    assert e.field == "parameter_set.rho1" and "varrho(0, 0) = 0.25" in e.problem
    s["scheduling"]["rho1"] = "x1 + 0.2"            # on the boundary of [-0.2, 0.2]: admissible
    m = model_from_dict(s, "ex.toml")
    np.testing.assert_allclose(m.schedule(np.zeros(2), np.zeros(1)), [0.2, 0.0])


def test_io_input_bounds_at_rest():
    s = robot()
    s["input_bounds"]["tau1"] = [0.1, 5.0]
    e = refused(s, source="robot.toml")
    assert e.field == "input_bounds.tau1"


def test_io_reference_set_needs_admissible_steady_inputs():
    m = model_from_dict(robot(), "robot.toml")
    r = m._reference_points()
    u_s, _ = m.steady_input(r)
    need = np.abs(u_s[:, 1]).max()                    # gravity torque of joint 2 over the grid
    assert need == pytest.approx(0.3264, rel=1e-9)     # b4 at theta1 + theta2 = -pi/2 (a grid point)
    s = robot()
    s["input_bounds"]["tau2"] = [-0.3, 0.3]
    e = refused(s, source="robot.toml")
    assert e.field == "reference_set" and "tau2 = " in e.problem and "input_bounds.tau2" in e.problem
    s["input_bounds"]["tau2"] = [-0.33, 0.33]
    model_from_dict(s, "robot.toml")
    s = robot()
    s["reference_set"]["theta2"] = [-4.0, 4.0]        # rho2 = theta2_1 leaves [-pi, pi]
    e = refused(s, source="robot.toml")
    assert e.field == "reference_set" and "parameter_set.rho2" in e.problem


def test_every_example_still_loads():
    for p in sorted(EXAMPLES.glob("*.toml")):
        with bounded(20):
            m = load_model(p)
        assert m.n > 0


# ------------------------------------------------------------------ size caps in lpvcert.params
def test_grid_caps_name_value_limit_and_memory():
    box = Box(np.tile([-1.0, 1.0], (8, 1)))
    with pytest.raises(ResourceLimit) as info:
        grid(box, 10)
    e = info.value
    assert e.field == "grid points" and e.value == 10 ** 8 and e.limit == MAX_GRID_POINTS
    assert f"{10 ** 8 * 8 * 8 / 2 ** 20:.3g} MiB" in str(e)
    with pytest.raises(ResourceLimit) as info:
        grid(Box(np.array([[-1.0, 1.0]])), MAX_GRID_PER_AXIS + 1)
    assert info.value.field == "grid" and info.value.value == MAX_GRID_PER_AXIS + 1
    assert grid(Box(np.array([[-1.0, 1.0]])), MAX_GRID_PER_AXIS).shape == (MAX_GRID_PER_AXIS, 1)
    with pytest.raises(ResourceLimit):
        Box(np.tile([-1.0, 1.0], (20, 1))).vertices()


def test_rate_pair_and_basis_caps():
    box = Box(np.tile([-1.0, 1.0], (4, 1)))
    pts = grid(box, 20)                       # 160000 points x 3^4 offsets
    with pytest.raises(ResourceLimit) as info:
        rate_pairs(pts, box, np.tile([-0.1, 0.1], (4, 1)))
    assert info.value.field == "rate pairs" and info.value.value == 160000 * 81 > MAX_RATE_PAIRS
    with pytest.raises(ResourceLimit) as info:
        Basis.from_strings(["1"] * (MAX_BASIS_SIZE + 1), ["rho1"])
    assert info.value.field == "basis" and info.value.value == MAX_BASIS_SIZE + 1
    b = Basis.from_strings(["1", "2*rho1"], ["rho1"])
    np.testing.assert_allclose(b(np.array([[0.25]])), [[1.0, 0.5]])


# ------------------------------------------------------------------ property: load or ModelError
_atoms = st.sampled_from(["rho1", "rho2", "x1", "1", "0", "2", "10", "1e308", "0.5", "pi", "E", "nosuch", "-1"])
_ops = st.sampled_from(["+", "-", "*", "/", "**", "^", "%", "//", "==", ", "])
_funcs = st.sampled_from(["sin", "cos", "exp", "log", "sqrt", "acos", "abs", "sinc", "atan2", "eval", "lambda"])


@st.composite
def expressions(draw, depth=0):
    kind = draw(st.integers(0, 6 if depth < 6 else 0))
    if kind == 0:
        return draw(_atoms)
    if kind in (1, 2):
        return f"{draw(expressions(depth + 1))} {draw(_ops)} {draw(expressions(depth + 1))}"
    if kind == 3:
        return f"{draw(_funcs)}({draw(expressions(depth + 1))})"
    if kind == 4:
        return "(" * draw(st.integers(1, 60)) + draw(expressions(depth + 1)) + ")" * draw(st.integers(0, 60))
    if kind == 5:
        return "-" * draw(st.integers(1, 30)) + draw(expressions(depth + 1))
    return draw(st.text(max_size=40))


_values = st.one_of(expressions(), st.integers(-10 ** 30, 10 ** 30), st.floats(allow_nan=True),
                    st.none(), st.booleans(), st.lists(expressions(), max_size=3),
                    st.dictionaries(st.text(max_size=5), expressions(), max_size=2))
_fields = st.sampled_from([("definitions", "a11"), ("definitions", "zz"), ("matrices", "A"), ("matrices", "B"),
                           ("scheduling", "rho1"), ("parameter_set", "rho1"), ("input_bounds", "u"),
                           ("cost", "Q"), ("cost", "R"), ("nonlinear", "x1"), ("synthesis", "objective"),
                           ("synthesis", "grid"), (None, "name"), (None, "states"), (None, "description")])


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(text=expressions())
def test_random_expressions_parse_or_raise_model_error(text):
    names = {n: sp.Symbol(n) for n in ("rho1", "rho2", "x1")}
    with bounded(5):
        try:
            e = parse_expression(text, names, "f")
        except ModelError as exc:
            assert "\n" not in str(exc) and str(exc).startswith("f")
            return
    assert isinstance(e, sp.Expr)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(edits=st.lists(st.tuples(_fields, _values, st.integers(0, 1), st.integers(0, 1)), min_size=1, max_size=4))
def test_random_model_dicts_load_or_raise_model_error(edits):
    s = ex32()
    for (table, key), value, i, j in edits:
        tab = s if table is None else s.setdefault(table, {})
        if not isinstance(tab, dict):
            continue
        rows = tab.get(key)
        if (table == "matrices" and isinstance(rows, list) and rows and all(isinstance(r, list) and r for r in rows)
                and not isinstance(value, (list, dict))):
            rows = copy.deepcopy(rows)              # one entry of the matrix
            row = rows[min(i, len(rows) - 1)]
            row[min(j, len(row) - 1)] = value
            value = rows
        tab[key] = value
    with bounded(5):
        try:
            m = model_from_dict(s, "rand.toml")
        except ModelError as exc:
            assert "\n" not in str(exc) and str(exc).startswith("rand.toml")
            return
    A, B = m.AB(np.zeros((1, m.n_rho)))
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(B))


# ------------------------------------------------------------------ through the command line
def test_cli_synthesize_refuses_a_power_tower_in_one_line(tmp_path, capsys):
    from lpvcert.cli import main
    text = (EXAMPLES / "example_3_2.toml").read_text()
    text = text.replace('a12 = "-2/3 + 0.1*rho2"', 'a12 = "-2/3 + 0.1*rho2"\nzz = "10**10**10"')
    text = text.replace('A = [["a11", "a12"]', 'A = [["a11 + 1e-30*zz", "a12"]')
    f = tmp_path / "zz.toml"
    f.write_text(text)
    with bounded(5):
        assert main(["synthesize", str(f), "--out", str(tmp_path / "zz.json"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{f}: definitions.zz: '10**10**10': exponent" in err
    assert not (tmp_path / "zz.json").exists()


def test_cli_verify_refuses_a_power_tower_in_a_certificate_basis(tmp_path, capsys):
    import json
    from lpvcert.cli import main
    cert = json.loads((EXAMPLES.parent / "certificates" / "adip.corollary-3.1.affine.json").read_text())
    cert["result"]["Y"]["basis"][0] = "10**10**10"
    f = tmp_path / "hostile.json"
    f.write_text(json.dumps(cert))
    with bounded(10):
        assert main(["verify", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "basis[0]: '10**10**10': exponent" in err
