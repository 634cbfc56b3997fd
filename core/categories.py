"""ShapeNet synsets of the Scan2CAD benchmark classes."""
from __future__ import annotations

BENCHMARK_CLASSES = {
    "02808440": "bathtub",
    "02871439": "bookshelf",
    "02933112": "cabinet",
    "03001627": "chair",
    "03211117": "display",
    "04256520": "sofa",
    "04379243": "table",
    "02747177": "trash bin",
}
OTHER = "other"
# The order of the paper's Table 2.
CLASS_ORDER = ["bathtub", "bookshelf", "cabinet", "chair", "display", "sofa", "table", "trash bin", OTHER]

# Synsets of the "other" classes the project's own data uses (real ShapeNet ids).
OTHER_SYNSETS = {
    "02818832": "bed",
    "03636649": "lamp",
    "03991062": "pot",
    "02801938": "basket",
    "03928116": "piano",
    "03207941": "dishwasher",
    "02773838": "bag",
}
SYNSET_NAMES = {**BENCHMARK_CLASSES, **OTHER_SYNSETS}


def benchmark_class(catid: str) -> str:
    """The benchmark class of a synset: one of the eight, or "other"."""
    return BENCHMARK_CLASSES.get(catid, OTHER)


def category_name(catid: str) -> str:
    """A readable name for a synset (the synset itself when unknown)."""
    return SYNSET_NAMES.get(catid, catid)


def catid_for_name(name: str) -> str | None:
    """The synset of a readable category name, or None."""
    name = name.strip().lower().replace("_", " ")
    for catid, known in SYNSET_NAMES.items():
        if known == name:
            return catid
    return None
