"""The split world and bridge modules: old import paths keep working, sizes stay small.

``sim_bridge.world`` and ``sim_bridge.bridge`` were one module each; they now re-export what
the modules split out of them define, so ``from sim_bridge.world import X`` still works for every
public X the old module had, and for anything public added to the parts since.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

pytest.importorskip("pybullet")

SIM_BRIDGE = Path(__file__).resolve().parents[1] / "sim_bridge"

# The public names sim_bridge/world.py and sim_bridge/bridge.py defined before the split.
OLD_WORLD_NAMES = frozenset(
    "AREA_RANGE COLORS DOOR_WIDTHS MAP_MODES MIN_ROOM_SIDE OUTER_WALL_THICKNESS RESOLUTION "
    "ROBOT_RADIUS STRUCTURE_KINDS StartGoal WALL_HEIGHT WALL_THICKNESS WorldMap area_m2 "
    "clearance_map connected_components describe draw_world free_space generate_world "
    "geodesic_distance load_ros_map load_world map_from_world map_origin merge_cells named_world "
    "plan_raster plot_world sample_start_goal view_box world_from_map world_split".split()
)
OLD_BRIDGE_NAMES = frozenset(
    "Bridge BridgeConfig BridgeStats MAX_LAG_S PHYSICS EpisodePlan home_pose plan_task".split()
)
FACADES = {
    "world": (
        OLD_WORLD_NAMES,
        ("world_gen", "world_furniture", "world_geometry", "reachability", "ros_map", "world_draw"),
    ),
    "bridge": (OLD_BRIDGE_NAMES, ("bridge_config", "bridge_episodes", "bridge_loops")),
}


def _defined_public(module: str) -> set[str]:
    """Public names a module defines itself (not the ones it imports)."""
    tree = ast.parse((SIM_BRIDGE / f"{module}.py").read_text())
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names |= {t.id for t in node.targets if isinstance(t, ast.Name)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
    return {n for n in names if not n.startswith("_")}


@pytest.mark.parametrize("facade", sorted(FACADES))
def test_the_old_module_re_exports_every_name_of_its_parts(facade: str) -> None:
    old_names, parts = FACADES[facade]
    front = importlib.import_module(f"sim_bridge.{facade}")
    exported = set(front.__all__)
    assert old_names <= exported, sorted(old_names - exported)
    for part in parts:
        module = importlib.import_module(f"sim_bridge.{part}")
        defined = _defined_public(part)
        assert defined <= exported, f"sim_bridge.{part}: {sorted(defined - exported)}"
        for name in defined:  # the same object, not a copy
            assert getattr(front, name) is getattr(module, name), name


def test_the_split_modules_stay_small() -> None:
    for module in (*FACADES, *(p for _, parts in FACADES.values() for p in parts), "sim_backend"):
        lines = len((SIM_BRIDGE / f"{module}.py").read_text().splitlines())
        assert lines <= 600, f"sim_bridge/{module}.py has {lines} lines"
