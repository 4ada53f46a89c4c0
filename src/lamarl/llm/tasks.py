"""Task definitions as data: what the prompt says about a task, which APIs it uses, its reference bundle.

A second task needs a new :class:`TaskDefinition` here (and its basic APIs and reference bundle in
:mod:`lamarl.functions`), not new pipeline code. The texts are the user's side of the prompt: the
environment description, the task description in the user's words, the task-specific chain-of-thought
questions (the general four live in :mod:`lamarl.llm.prompts`) and notes.
"""

from __future__ import annotations

from dataclasses import dataclass

from lamarl.errors import ConfigError
from lamarl.functions.api import Mode


@dataclass(frozen=True)
class TaskDefinition:
    name: str
    version: int  # bump when any text below changes (recorded in each bundle's provenance)
    environment: str
    task: str
    cot_questions: tuple[str, ...]  # task-specific, asked after the paper's four general ones
    notes: tuple[str, ...]
    api_mode: Mode  # the mode the functions are written in (the paper's: "robot")
    reference_bundle: str  # the bundle the judge compares candidates with


ASSEMBLY = TaskDefinition(
    name="assembly",
    version=1,
    environment=(
        "The target region is a connected shape discretised into a grid of cells; each cell has side length "
        "l_cell and its centre is its position. A swarm of n_robots identical disk robots moves in the plane. "
        "A robot's state is its position and velocity; it moves under an active force that it chooses (its "
        "action: a 2-D vector, each component in [-1, 1]) and passive elastic forces from contacts. Each robot "
        "senses, within its sensing radius r_sense, its neighbours (their positions and velocities) and the "
        "cells (their positions). Each robot has a collision radius r_avoid: two robots collide when they are "
        "closer than 2 * r_avoid, and a cell is occupied when some robot is within r_avoid of its centre. "
        "Robots only know their local surroundings, they are all alike, and no robot is assigned a goal."
    ),
    task=(
        "Make the robots assemble into the target shape: each robot should enter the target region, avoid "
        "collisions with the other robots, synchronise its motion with its neighbours to reduce oscillation, "
        "and explore the unoccupied cells so that the swarm spreads evenly over the whole shape."
    ),
    cot_questions=(
        "Inside the region, how can a robot decide from the positions of the unoccupied cells it senses "
        "whether it sits at the interior of those unoccupied cells rather than at their edge?",
    ),
    notes=("Forming the overall shape is what training will achieve; it is not a condition the reward checks.",),
    api_mode="robot",
    reference_bundle="paper",
)

TASKS: dict[str, TaskDefinition] = {ASSEMBLY.name: ASSEMBLY}


def get_task(name: str) -> TaskDefinition:
    try:
        return TASKS[name]
    except KeyError:
        raise ConfigError(f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}") from None
