"""Kinds of town, as data: what fills the blocks of a downtown, a suburb, a campus, an estate.

``classic`` is the town the simulator has always built (and the shipped weights were trained
on); it has no :class:`Style` and :class:`sim.town.Town` builds it exactly as before. The other
kinds share one generator, driven by these numbers: lot widths and what a lot holds (a
building, a fenced yard, a park with clusters of trees and bushes, an open plaza, a parking
lot, an industrial yard with containers and tanks), building sizes and facade detail (floor
ledges and window ribs, balconies, gable roofs, roof units), what closes a lot's front
(hedge, wall, fence), street trees, lights and clutter, and how hilly the ground is.
"""

from __future__ import annotations

from dataclasses import dataclass

from model.errors import ConfigError

LOT_KINDS = ("building", "yard", "park", "plaza", "parking", "works")
FRONTS = ("none", "hedge", "wall", "fence")


@dataclass(frozen=True)
class Style:
    """How one kind of town fills its blocks (metres unless said otherwise)."""

    lot_width: tuple[float, float]
    lots: tuple[float, ...]  # probability of each of LOT_KINDS
    width_share: tuple[float, float]  # building width / lot width
    depth: tuple[float, float]  # building depth / half block depth
    setback: tuple[float, float]
    height: tuple[float, float]
    tall_share: float  # of buildings drawn from ``tall``
    tall: tuple[float, float]
    floor: float  # ledge every ``floor`` m up a facade; 0: none
    rib: float  # vertical rib every ``rib`` m along a facade; 0: none
    balcony_share: float  # of buildings with balconies on their street side
    gable_share: float  # of buildings with a gable roof (houses)
    roof_units: tuple[int, int]  # boxes on a flat roof, at most
    fronts: tuple[float, ...]  # probability of each of FRONTS
    side_fences: float  # probability that a lot is fenced from its neighbour
    street_trees: float  # probability that a street side is tree-lined
    tree_gap: tuple[float, float]
    light_gap: tuple[float, float]
    street_parking: float  # probability that a street side allows parking
    clutter_gap: tuple[float, float]
    ground_amplitude: float  # hills: the slope a vehicle pitches and rolls on


KINDS: dict[str, Style | None] = {
    "classic": None,
    "downtown": Style(lot_width=(10, 26), lots=(0.82, 0.0, 0.04, 0.10, 0.04, 0.0), width_share=(0.97, 1.0),
                      depth=(0.6, 0.95), setback=(0.0, 0.6), height=(12, 40), tall_share=0.2, tall=(40, 70),
                      floor=3.4, rib=3.0, balcony_share=0.3, gable_share=0.0, roof_units=(0, 4),
                      fronts=(1.0, 0.0, 0.0, 0.0), side_fences=0.0, street_trees=0.4, tree_gap=(8, 14),
                      light_gap=(20, 28), street_parking=0.6, clutter_gap=(15, 35), ground_amplitude=1.2),
    "suburb": Style(lot_width=(14, 22), lots=(0.8, 0.08, 0.12, 0.0, 0.0, 0.0), width_share=(0.45, 0.7),
                    depth=(0.25, 0.4), setback=(5, 9), height=(3, 6.5), tall_share=0.0, tall=(6.5, 8),
                    floor=2.8, rib=3.0, balcony_share=0.05, gable_share=0.85, roof_units=(0, 0),
                    fronts=(0.2, 0.35, 0.15, 0.3), side_fences=0.5, street_trees=0.8, tree_gap=(9, 18),
                    light_gap=(30, 45), street_parking=0.8, clutter_gap=(25, 60), ground_amplitude=3.0),
    "campus": Style(lot_width=(35, 70), lots=(0.45, 0.0, 0.3, 0.1, 0.15, 0.0), width_share=(0.5, 0.85),
                    depth=(0.35, 0.6), setback=(6, 18), height=(8, 22), tall_share=0.1, tall=(22, 35),
                    floor=3.8, rib=3.5, balcony_share=0.0, gable_share=0.0, roof_units=(1, 5),
                    fronts=(0.6, 0.3, 0.1, 0.0), side_fences=0.0, street_trees=0.75, tree_gap=(8, 16),
                    light_gap=(25, 35), street_parking=0.3, clutter_gap=(30, 60), ground_amplitude=1.5),
    "industrial": Style(lot_width=(30, 70), lots=(0.55, 0.0, 0.05, 0.0, 0.1, 0.3), width_share=(0.8, 0.95),
                        depth=(0.6, 0.9), setback=(3, 12), height=(7, 14), tall_share=0.05, tall=(14, 22),
                        floor=0.0, rib=5.0, balcony_share=0.0, gable_share=0.0, roof_units=(1, 6),
                        fronts=(0.3, 0.0, 0.2, 0.5), side_fences=0.4, street_trees=0.2, tree_gap=(15, 30),
                        light_gap=(35, 50), street_parking=0.5, clutter_gap=(20, 40), ground_amplitude=0.5),
}


def style(kind: str) -> Style | None:
    """The style of a kind of town (None for ``classic``)."""
    if kind not in KINDS:
        raise ConfigError(f"unknown town kind {kind!r}; expected one of {', '.join(KINDS)}")
    return KINDS[kind]
