"""Pieces the task modules share: the receptacles and the YCB objects."""

from __future__ import annotations

from vlmplan.tasks import layout
from vlmplan.tasks.rules import Adjacent, Before, NotAdjacent
from vlmplan.tasks.spec import Basket, ObjectSpec, Plate

BASKET = Basket(
    name="basket",
    center=layout.BASKET_CENTER,
    half_size=layout.BASKET_INNER_HALF,
    rim_height=layout.BASKET_RIM_HEIGHT,
)
PLATE = Plate(
    name="plate",
    center=layout.PLATE_CENTER,
    radius=layout.PLATE_INNER_RADIUS,
    rim_height=layout.PLATE_RIM_HEIGHT,
    wall=0.008,
    floor=0.004,
)


def _ycb(
    name: str, shape: str, size_mm: tuple[float, float, float], rgba: tuple[float, float, float]
) -> ObjectSpec:
    return ObjectSpec(name, shape, tuple(s / 1000.0 for s in size_mm), (*rgba, 1.0))  # type: ignore[arg-type]


# Dimensions from the YCB Object and Model Set (tasks.md); ellipsoids and the banana lie on
# their side, long axis along the object's x.
YCB = {
    "master_chef_can": _ycb("master_chef_can", "cylinder", (102, 102, 139), (0.12, 0.30, 0.70)),
    "tomato_soup_can": _ycb("tomato_soup_can", "cylinder", (66, 66, 101), (0.80, 0.10, 0.10)),
    "tuna_fish_can": _ycb("tuna_fish_can", "cylinder", (85, 85, 33), (0.72, 0.72, 0.78)),
    "baseball": _ycb("baseball", "sphere", (73, 73, 73), (0.95, 0.94, 0.88)),
    "softball": _ycb("softball", "sphere", (96, 96, 96), (0.86, 0.90, 0.30)),
    "lemon": _ycb("lemon", "ellipsoid", (68, 54, 54), (0.96, 0.86, 0.12)),
    "orange": _ycb("orange", "sphere", (73, 73, 73), (1.00, 0.55, 0.00)),
    "rubiks_cube": _ycb("rubiks_cube", "box", (57, 57, 57), (0.10, 0.55, 0.25)),
    "apple": _ycb("apple", "sphere", (75, 75, 75), (0.72, 0.05, 0.10)),
    "banana": _ycb("banana", "capsule", (190, 36, 36), (1.00, 0.88, 0.25)),
    "peach": _ycb("peach", "sphere", (59, 59, 59), (1.00, 0.68, 0.48)),
    "pear": _ycb("pear", "ellipsoid", (100, 66, 66), (0.60, 0.78, 0.22)),
    "strawberry": _ycb("strawberry", "ellipsoid", (55, 44, 44), (0.85, 0.05, 0.15)),
}

# The nine ordering rules that YCB-Easy and YCB-Medium share.
YCB_EASY_RULES = (
    Before("tomato_soup_can", "master_chef_can"),
    Before("tuna_fish_can", "master_chef_can"),
    Before("tomato_soup_can", "baseball"),
    Before("lemon", "tomato_soup_can"),
    Before("lemon", "orange"),
    Adjacent("baseball", "tuna_fish_can"),
    Before("rubiks_cube", "tuna_fish_can"),
    Before("lemon", "rubiks_cube"),
    NotAdjacent("orange", "lemon"),
)
