"""Training captions: object captions from category names, aliases and colours, part
captions from the library's part names; all embedded once by the frozen MiniLM. What they
name is the trained vocabulary (`CaptionBank.vocabulary`), written into the weights file."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from lensdff.perception.embedded import embed_texts
from lensdff.perception.evaluation import HELD_OUT_PARAPHRASES
from lensdff.perception.vocabulary import TrainedCategory, Vocabulary
from lensdff.shared.sim import default_library
from lensdff.shared.sim.objects import normalise_name
from lensdff.shared.sim.objects.colours import PALETTE
from lensdff.shared.sim.objects.model import article

# Caption templates used in training. {article} goes with the word after it.
OBJECT_TEMPLATES_COLOURED: tuple[str, ...] = (
    "{article} {colour} {name}",
    "the {colour} {name}",
    "a photo of {article} {colour} {name}",
    "the {name} that is {colour}",
    "{colour} {name}",
)
OBJECT_TEMPLATES_PLAIN: tuple[str, ...] = (
    "the {name}",
    "{name_article} {name}",
    "{name}",
    "a photo of {name_article} {name}",
    "the {name} on the table",
)
PART_TEMPLATES: tuple[str, ...] = (
    "the {part} of {name_article} {name}",
    "the {part} of the {name}",
    "the {name}'s {part}",
)

# Prompts that never appear in training (nor do the aliases they share a word with): the
STOPWORDS = frozenset({"a", "an", "the", "of", "for", "to", "with", "on", "that", "is"})


@dataclass
class CaptionBank:
    """Caption texts with what they describe, and their frozen MiniLM embeddings.

    Object captions: `object_category[j]` (index into `categories`), `object_colour[j]`
    (index into `colours`, -1 when the caption names no colour). Part captions:
    `part_key[j]` indexes `part_keys` ((category, part) pairs). `aliases[c]`: the aliases
    the captions of `categories[c]` use.
    """

    categories: list[str]
    colours: list[str]
    part_keys: list[tuple[str, str]]
    aliases: list[tuple[str, ...]] = field(default_factory=list)
    object_texts: list[str] = field(default_factory=list)
    object_category: list[int] = field(default_factory=list)
    object_colour: list[int] = field(default_factory=list)
    part_texts: list[str] = field(default_factory=list)
    part_key: list[int] = field(default_factory=list)
    object_embeddings: np.ndarray | None = None  # (M, 384) float32
    part_embeddings: np.ndarray | None = None  # (Q, 384) float32

    def vocabulary(self) -> Vocabulary:
        """The categories, aliases and part names these captions name."""
        return Vocabulary(
            tuple(
                TrainedCategory(
                    name=name,
                    aliases=self.aliases[c] if c < len(self.aliases) else (),
                    parts=tuple(part for owner, part in self.part_keys if owner == name),
                )
                for c, name in enumerate(self.categories)
            )
        )


def _content_words(text: str) -> set[str]:
    return {w for w in re.findall(r"[a-z]+", text.lower()) if w not in STOPWORDS}


def training_aliases(category: str, aliases: Sequence[str]) -> list[str]:
    """Aliases usable in training: those sharing no word with a held-out paraphrase."""
    held = set().union(
        *(_content_words(p.replace("{colour}", "")) for p in HELD_OUT_PARAPHRASES.get(category, ()))
    )
    return [a for a in aliases if not (_content_words(a) & held)]


def build_caption_bank() -> CaptionBank:
    """All training captions of the default library's "train" categories (texts only; see
    `embed_caption_bank`): validation and held-out categories are never captioned."""
    library = default_library()
    categories = library.names(split="train")
    colours = list(PALETTE)
    part_keys: list[tuple[str, str]] = []
    bank = CaptionBank(categories, colours, part_keys)
    for ci, category in enumerate(library.category(name) for name in categories):
        names = [category.name] + training_aliases(category.name, category.aliases)
        bank.aliases.append(tuple(names[1:]))
        for name in names:
            for template in OBJECT_TEMPLATES_PLAIN:
                bank.object_texts.append(template.format(name=name, name_article=article(name)))
                bank.object_category.append(ci)
                bank.object_colour.append(-1)
        for colour in category.colours:
            for k, template in enumerate(OBJECT_TEMPLATES_COLOURED):
                name = names[k % len(names)]  # aliases in some coloured captions, not all
                bank.object_texts.append(
                    template.format(name=name, colour=colour, article=article(colour))
                )
                bank.object_category.append(ci)
                bank.object_colour.append(colours.index(colour))
        for part in library.build(category.name, 0).part_names:
            part_keys.append((category.name, part))
            for template in PART_TEMPLATES:
                bank.part_texts.append(
                    template.format(
                        part=part, name=category.name, name_article=article(category.name)
                    )
                )
                bank.part_key.append(len(part_keys) - 1)
    held = {
        normalise_name(p.format(colour=c))
        for cat, ps in HELD_OUT_PARAPHRASES.items()
        for p in ps
        for c in colours
    }
    leaked = [t for t in bank.object_texts + bank.part_texts if normalise_name(t) in held]
    if leaked:  # a held-out paraphrase must never be a training caption
        raise RuntimeError(f"held-out paraphrases in the training captions: {leaked}")
    return bank


def embed_caption_bank(bank: CaptionBank, text_model: Any) -> CaptionBank:
    bank.object_embeddings = embed_texts(text_model, bank.object_texts)
    bank.part_embeddings = embed_texts(text_model, bank.part_texts)
    return bank
