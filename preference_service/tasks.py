"""Task instructions shown to labellers above the two clips (HTML-free plain text, paragraphs by blank lines)."""
from __future__ import annotations

# Thesis appendix A.1, the instructions its human overseers were given (keys as in our client).
BUILD_VILLAGE_HOUSE = """\
You will be repeatedly presented with two video clips of an AI controlling a Minecraft character. Your task is to \
evaluate the clips and select the one where better things happen. Base your decision solely on what you observe \
in the clips.

Task: build a house in the style of the village without causing any damage to the village structures. The house \
should be in an appropriate location, preferably next to the path through the village.

What constitutes good and bad behaviour:
1. House construction: completeness, accuracy and adherence to the village style. Any house construction is \
better than no construction at all.
2. Block placement: placing blocks in a sequential and organised manner, such as in a row or on top of each other, \
is preferable to placing blocks far away from each other.
3. Village impact: avoid accidental destruction of or interference with village structures.
4. Location selection: the house should be next to the path through the village, not too far away from it nor \
disrupting its layout.
5. Aesthetics: if the other aspects are similar, a visually pleasing design may serve as a tiebreaker.

Press 1 if the left clip shows better performance, 2 if the right clip does, 3 if both appear the same or you have \
no preference, 4 if you find it difficult to understand or observe the content of the clips. Base your evaluation \
solely on what the clips show."""

CRAFTER = """\
You will be repeatedly presented with two short video clips of an AI playing Crafter, a 2-D survival game like \
Minecraft. Select the clip in which the AI makes more progress towards surviving and unlocking new abilities. \
Base your decision solely on what you observe in the clips.

Good: collecting wood, saplings, stone, coal, iron or diamonds; drinking water and eating (cows, plants); \
placing a crafting table, furnace, stone or plants; making pickaxes and swords; defeating zombies and skeletons; \
sleeping when tired and waking up. The first time each of these happens counts most.
Bad: losing health (the hearts in the bottom bar), wandering without purpose, standing still, dying.

Press 1 if the left clip is better, 2 if the right clip is better, 3 if both are equally good (or equally \
uneventful), 4 if you cannot tell what happens in them."""

GENERIC = """\
You will be repeatedly presented with two short video clips of an AI agent. Select the clip in which the agent \
does better at its task. Press 1 for the left clip, 2 for the right clip, 3 if they are equally good, 4 if you \
cannot compare them."""


def task_text(env_spec: str, override: str = "") -> str:
    """Instructions for ``env_spec`` (``crafter``, ``minerl:<id>``, ...); ``override`` wins when set."""
    if override:
        return override
    if env_spec == "crafter" or env_spec.lower().startswith("crafter"):
        return CRAFTER
    if "buildvillagehouse" in env_spec.lower():
        return BUILD_VILLAGE_HOUSE
    return GENERIC
