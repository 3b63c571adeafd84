"""One normalisation for every text that meets the text encoder: label names and queries.

Label names come from datasets spelled as identifiers (``kleenex_tissue_box``), queries are typed
by people (``Kleenex tissue box``). Both go through :func:`normalize_text` before they are
embedded, at build time (:func:`clipfields.dataset.build_dataset`) and at query time
(:meth:`clipfields.memory.Memory.embed_text`), so a label typed as the dataset spells it is the
same text the field was trained on.

Prompt templates (:data:`TEMPLATES`) wrap a normalised *query* before embedding (label names
are embedded as they are, at build time). :data:`DEFAULT_TEMPLATE` is the one ``python -m
clipfields.eval.queries --calibrate --scenes apc,apartment,home1,home2,home3`` chose on those
scenes' calibration queries (best hit rate, then best found-rule recall minus false-positive
rate); ``plain`` embeds a query as the labels are embedded; see docs/results.md.
"""

from __future__ import annotations

import re
import unicodedata

#: Prompt templates tried by the query evaluation; ``{}`` is the normalised text. An ensemble
#: averages the normalised embeddings of several templates.
TEMPLATES: dict[str, tuple[str, ...]] = {
    "plain": ("{}",),
    "a": ("a {}",),
    "photo": ("a photo of a {}",),
    "scene": ("there is a {} in the scene",),
    "ensemble": ("{}", "a {}", "a photo of a {}", "there is a {} in the scene"),
}

#: The query template :class:`clipfields.memory.Memory` uses by default.
DEFAULT_TEMPLATE = "plain"

_SPACE = re.compile(r"\s+")


def normalize_text(text: str) -> str:
    """The canonical spelling of a label or query: Unicode NFKC, underscores and runs of
    whitespace become one space, stripped, lower-cased (``"Kleenex_Tissue  box "`` ->
    ``"kleenex tissue box"``)."""
    t = unicodedata.normalize("NFKC", str(text)).replace("_", " ")
    return _SPACE.sub(" ", t).strip().lower()


def apply_template(text: str, template: str) -> str:
    """``template`` (with one ``{}``) filled with the normalised ``text``."""
    return template.replace("{}", normalize_text(text))


def template_texts(texts: list[str], name: str = "plain") -> list[list[str]]:
    """For each text, the prompts of template set ``name`` (:data:`TEMPLATES`)."""
    if name not in TEMPLATES:
        raise ValueError(f"unknown prompt template {name!r}; use one of {', '.join(TEMPLATES)}")
    return [[apply_template(t, tpl) for tpl in TEMPLATES[name]] for t in texts]


__all__ = ["DEFAULT_TEMPLATE", "TEMPLATES", "apply_template", "normalize_text", "template_texts"]
