"""Write the UI's sample pairs to static/examples/ (run once; the PNGs are committed).

pair1, pair2: held-out synthetic scenes (seeds never used for training), 512x256.
pair3: scikit-image's public-domain NASA "rocket" photograph with its right view rendered
from a known smooth disparity field (model/data/evalsets.py).

    python tools/make_examples.py
"""

from __future__ import annotations

from pathlib import Path

from PIL import Image

from model.data.evalsets import photo_pair, photographs, synthetic_pairs

OUT = Path(__file__).resolve().parent.parent / "static" / "examples"


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    pairs = synthetic_pairs(2, 256, 512, start=50_000)
    photos = photographs()
    if "rocket" in photos:
        pairs.append(photo_pair("rocket", photos["rocket"], seed=7, width=512, max_disparity=32))
    for i, pair in enumerate(pairs, start=1):
        Image.fromarray(pair.left).save(OUT / f"pair{i}_left.png", optimize=True)
        Image.fromarray(pair.right).save(OUT / f"pair{i}_right.png", optimize=True)
        print(f"pair{i}: {pair.name} {pair.left.shape[1]}x{pair.left.shape[0]}")


if __name__ == "__main__":
    main()
