"""What a model card's "Use" example asks: the string its snippet assigns to `prompt`."""

from __future__ import annotations

import ast


def card_snippet(card_text: str) -> str:
    """The first ```python block of a model card's text."""
    return card_text.split("```python\n", 1)[1].split("```", 1)[0]


def card_example_prompt(card_text: str) -> str:
    """The value of `prompt = (...)` in the card's snippet (adjacent literals joined), which must parse."""
    tree = ast.parse(card_snippet(card_text))
    (value,) = [
        node.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Assign) and [getattr(t, "id", None) for t in node.targets] == ["prompt"]
    ]
    return ast.literal_eval(value)
