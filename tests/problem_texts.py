"""Small problem files shared by the error tests."""

TINY = """\
name = "tiny"
[path]
start = [0.45, -0.15, 0.45, -0.3, 0.0]
hold_start = 0.02
hold_end = 0.02
[[path.segments]]
type = "line"
to = [0.45, -0.145, 0.45, -0.3, 0.0]
[path.limits]
v_max = 0.08
a_max = 0.3
j_max = 3.0
[mpc]
horizon = 3
"""
"""A problem file with one short line: the smallest closed loop (horizon 3)."""
