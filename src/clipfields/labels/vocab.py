"""Vocabularies: the default ScanNet200 class names and loading a user's list or file."""

from __future__ import annotations

from pathlib import Path

from clipfields.errors import ClipFieldsError

# The 200 ScanNet200 class names (Rozenberszki et al. 2022), in the benchmark's order; the
# CLIP-Fields reference code prompts its detector with these.
SCANNET200 = (
    "wall", "chair", "floor", "table", "door", "couch", "cabinet", "shelf", "desk",
    "office chair", "bed", "pillow", "sink", "picture", "window", "toilet", "bookshelf",
    "monitor", "curtain", "book", "armchair", "coffee table", "box", "refrigerator", "lamp",
    "kitchen cabinet", "towel", "clothes", "tv", "nightstand", "counter", "dresser", "stool",
    "cushion", "plant", "ceiling", "bathtub", "end table", "dining table", "keyboard", "bag",
    "backpack", "toilet paper", "printer", "tv stand", "whiteboard", "blanket",
    "shower curtain", "trash can", "closet", "stairs", "microwave", "stove", "shoe",
    "computer tower", "bottle", "bin", "ottoman", "bench", "board", "washing machine",
    "mirror", "copier", "basket", "sofa chair", "file cabinet", "fan", "laptop", "shower",
    "paper", "person", "paper towel dispenser", "oven", "blinds", "rack", "plate",
    "blackboard", "piano", "suitcase", "rail", "radiator", "recycling bin", "container",
    "wardrobe", "soap dispenser", "telephone", "bucket", "clock", "stand", "light",
    "laundry basket", "pipe", "clothes dryer", "guitar", "toilet paper holder", "seat",
    "speaker", "column", "bicycle", "ladder", "bathroom stall", "shower wall", "cup",
    "jacket", "storage bin", "coffee maker", "dishwasher", "paper towel roll", "machine",
    "mat", "windowsill", "bar", "toaster", "bulletin board", "ironing board", "fireplace",
    "soap dish", "kitchen counter", "doorframe", "toilet paper dispenser", "mini fridge",
    "fire extinguisher", "ball", "hat", "shower curtain rod", "water cooler",
    "paper cutter", "tray", "shower door", "pillar", "ledge", "toaster oven", "mouse",
    "toilet seat cover dispenser", "furniture", "cart", "storage container", "scale",
    "tissue box", "light switch", "crate", "power outlet", "decoration", "sign",
    "projector", "closet door", "vacuum cleaner", "candle", "plunger", "stuffed animal",
    "headphones", "dish rack", "broom", "guitar case", "range hood", "dustpan",
    "hair dryer", "water bottle", "handicap bar", "purse", "vent", "shower floor",
    "water pitcher", "mailbox", "bowl", "paper bag", "alarm clock", "music stand",
    "projector screen", "divider", "laundry detergent", "bathroom counter", "object",
    "bathroom vanity", "closet wall", "laundry hamper", "bathroom stall door",
    "ceiling light", "trash bin", "dumbbell", "stair rail", "tube", "bathroom cabinet",
    "cd case", "closet rod", "coffee kettle", "structure", "shower head",
    "keyboard piano", "case of water bottles", "coat rack", "storage organizer",
    "folded chair", "fire alarm", "power strip", "calendar", "poster", "potted plant",
    "luggage", "mattress",
)  # fmt: skip
assert len(SCANNET200) == 200


def load_vocabulary(spec: str | list[str] | None) -> list[str] | None:
    """A user vocabulary from a list, a file (one name per line, ``#`` comments) or a string
    of comma-separated names. None stays None (the caller's default applies).

    Names are stripped; duplicates are dropped keeping the first. Raises
    :class:`ClipFieldsError` naming the file when the result is empty.
    """
    if spec is None:
        return None
    origin = "BuildConfig.vocabulary"
    if isinstance(spec, str):
        p = Path(spec)
        if p.is_file():
            origin = str(p)
            try:
                text = p.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as e:
                raise ClipFieldsError(f"{p}: cannot read vocabulary file ({e})") from None
            names = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
        elif ("," not in spec) and (p.suffix in {".txt", ".csv", ".json"} or "/" in spec):
            raise ClipFieldsError(f"{p}: vocabulary file not found")
        else:
            names = [s.strip() for s in spec.split(",")]
    else:
        names = [str(s).strip() for s in spec]
    out: list[str] = []
    for n in names:
        if n and n not in out:
            out.append(n)
    if not out:
        raise ClipFieldsError(f"{origin}: the vocabulary is empty (no label names found)")
    return out
