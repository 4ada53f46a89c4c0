"""Layer 1, the AST allow-list (:mod:`lamarl.functions.safety.static`): what is rejected, with which reason and line."""

from __future__ import annotations

import pytest

from lamarl.functions.safety import ContractViolation, UnsafeCode, validate_source


def test_common_llm_idioms_are_accepted():
    source = '''
"""Module docstring."""
from_the_paper = 0.07  # a module constant
WEIGHTS: list = [1.0, 2.0]


def helper(x, scale=1.0, *rest, **options):
    return [v * scale for v in x if v is not None]


def compute_reward(robot_id: int) -> float:
    """Docstring."""
    _, v = get_robot_position_and_velocity(robot_id)
    cells = get_unoccupied_cells_position(robot_id)
    best = sorted(range(len(cells)), key=lambda k: float(np.sum(cells[k] ** 2)))
    total = 0.0
    for i, w in enumerate(WEIGHTS):
        total += w * i
    assert total >= 0, f"negative total {total:.2f}"
    values = {k: k * 2 for k in range(3)}
    first = next((j for j in get_neighbor_id_list(robot_id) if j != robot_id), None)
    label = "robot " + str(robot_id) + ("" if first is None else " near %d" % first)
    if (n := len(best)) > 0 and values.get(1) == 2 and math.isfinite(np.linalg.norm(v)):
        print("cells", n)
    del values[0]
    return 1 if is_within_target_region(robot_id) and len(cells) > 0 and total > 0 else 0
'''
    validate_source(source, "reward.py", "robot", "reward")


def test_long_flat_expressions_are_accepted():
    # a long sum is a deep tree: the rules walk it iteratively, so what parses is not too deep to check
    source = f"def compute_reward(robot_id):\n    return 0 * ({' + '.join(['robot_id'] * 600)})\n"
    validate_source(source, "reward.py", "robot", "reward")


def test_syntax_error_reports_its_line():
    with pytest.raises(UnsafeCode) as info:
        validate_source("def compute_reward(robot_id):\n    x = (1,\n    return 0\n", "reward.py", "robot", "reward")
    assert info.value.line in (2, 3) and "syntax" in info.value.reason
    assert str(info.value).startswith(f"reward.py:{info.value.line}: UnsafeCode:")


@pytest.mark.parametrize(
    "body, fragment",
    [
        ("x = robot_id.__class__", "__class__"),
        ("x = np.f2py.subprocess", "np.f2py"),
        ("x = np.lib.format", "np.lib"),
        ("x = np.memmap", "np.memmap"),
        ("x = np.testing", "np.testing"),
        ("x = np.load", "np.load"),
        ("x = np.fromfile", "np.fromfile"),
        ("x = np.linalg.lapack_lite", "np.linalg.lapack_lite"),
        ("x = math.factorial(10**6)", "math.factorial"),
        ("x = np.zeros(2).view", "'view'"),
        ("x = np.zeros(2).base", "'base'"),
        ("x = np.zeros(2).data", "'data'"),
        ("x = np.zeros(2).dumps()", "'dumps'"),
        ("x = int.mro()", "'mro'"),
        ("x = '__class__'", "'__'"),
        ("x = breakpoint()", "'breakpoint'"),
        ("x = memoryview(b'')", "'memoryview'"),
        ("x = super()", "'super'"),
        ("x = globals()", "'globals'"),
        ("x = chr(95)", "'chr'"),
        ("__x = 1", "'__x'"),
        ("np = 1", "'np' is reserved"),
        ("x = 1 << 10**9", "shift"),
        ("with x: pass", "with statements"),
        ("nonlocal x", "nonlocal"),
        ("yield 1", "yield"),
        ("x = [y async for y in range(3)]", "async"),
        ("x = get_neighbor_position_and_velocity()", "unknown name"),  # a batched-mode API
        ("with open(0) as f: pass", "with statements"),
        ("match robot_id:\n        case 0: pass", "match statements"),
    ],
)
def test_static_rejections(body, fragment):
    source = f"def compute_reward(robot_id):\n    {body}\n    return 0\n"
    with pytest.raises(UnsafeCode) as info:
        validate_source(source, "reward.py", "robot", "reward")
    assert fragment in info.value.reason
    assert info.value.line == 2


def test_module_level_rules():
    ok = "LIMIT = 2 * 0.1\ndef compute_reward(robot_id):\n    return 0\n"
    validate_source(ok, "reward.py", "robot", "reward")
    for bad, fragment in [
        ("LIMIT = 2 * r_avoid\n", "only available inside functions"),
        ("r_avoid = 1.0\n", "reserved name"),
        ("for i in range(3): pass\n", "module level"),
        ("compute_reward(0)\n", "module level"),
    ]:
        with pytest.raises(UnsafeCode, match=fragment):
            validate_source(bad + ok, "reward.py", "robot", "reward")


def test_entry_points_per_mode_and_kind():
    validate_source("def robot_policy():\n    return 0\n", "policy.py", "batched", "policy")
    with pytest.raises(ContractViolation, match="missing function"):
        validate_source("def robot_policy():\n    return 0\n", "reward.py", "batched", "reward")
    with pytest.raises(ContractViolation, match="wrong signature"):
        validate_source("def robot_policy():\n    return 0\n", "policy.py", "robot", "policy")
    with pytest.raises(ContractViolation, match="wrong signature"):
        validate_source("def robot_policy(*robot_id):\n    return 0\n", "policy.py", "robot", "policy")
    with pytest.raises(ValueError):
        validate_source("", "x.py", "vectorised", "reward")
