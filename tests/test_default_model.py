"""The embedded default checkpoint: present, intact, and giving sensible output."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from model import Predictor, load_model
from model.checkpoint import DEFAULT_CHECKPOINT, file_sha256
from model.data.io import read_image
from model.data.textures import credits_asked, folder_digest

STATIC = Path(__file__).resolve().parent.parent / "static" / "examples"
CARD = DEFAULT_CHECKPOINT.with_suffix(".json")


def test_default_weights_match_their_recorded_hash():
    recorded = json.loads(CARD.read_text())["sha256"]
    assert file_sha256(DEFAULT_CHECKPOINT) == recorded
    assert DEFAULT_CHECKPOINT.stat().st_size < 50e6


def test_default_loads_with_its_provenance_and_licence():
    model = load_model()
    assert model.metadata["sha256"] == json.loads(CARD.read_text())["sha256"]
    assert "embedded default" in model.metadata["provenance"]
    assert model.metadata["licence"].startswith("MIT")
    assert load_model("default").config == model.config


def test_default_licence_credits_the_texture_images_that_ask_for_it():
    """The weights' licence credits texture images that the recipe's folder lists as asking
    for it (CC BY), and nothing else; where a shipped stage trained on the folder as it is
    now (same content hash), every one of them."""
    folder = Path(__file__).resolve().parent.parent / "model" / "recipes" / "textures"
    credits = credits_asked(folder / "LICENSES.txt")
    assert credits, "the folder's CC BY photographs should be listed"
    licence = load_model().metadata["licence"]
    head, _, credited = licence.partition("; its training textures include crops of images "
                                          "that ask for credit: ")
    assert head.startswith("MIT") and credited, licence
    carried = [entry for entry in credits if entry in credited]
    assert "; ".join(carried) == credited, licence  # each credit a listed entry, whole
    stages = json.loads(CARD.read_text())["stages"]
    if any(s.get("texture_digest") == folder_digest(str(folder)) for s in stages):
        assert carried == credits, licence


def test_each_textured_stage_records_its_credits_and_the_licence_is_their_union():
    """Every shipped stage (and run averaged into one) that trained on a texture folder
    records the credits its folder asked for, so that a later export need not read a
    folder that has grown since; the weights' licence credits exactly their union."""
    runs = [run for stage in json.loads(CARD.read_text())["stages"]
            for run in [stage, *stage.get("average_of", [])]]
    textured = [run for run in runs if run.get("texture_digest")]
    assert textured and all("texture_credits" in run for run in textured)
    union: list[str] = []
    for run in textured:
        union += [entry for entry in run["texture_credits"] if entry not in union]
    licence = load_model().metadata["licence"]
    assert union and licence.endswith("that ask for credit: " + "; ".join(union)), licence


def test_default_gives_a_finite_disparity_of_the_right_size_on_the_sample_pair():
    left = read_image(STATIC / "pair1_left.png")
    right = read_image(STATIC / "pair1_right.png")
    result = Predictor(load_model(), device="cpu").predict(left, right)
    assert result.disparity.shape == left.shape[:2]
    assert np.isfinite(result.disparity).all() and np.isfinite(result.uncertainty).all()
    assert (result.uncertainty > 0).all()


def test_default_model_card_exists_and_names_the_recipe():
    card = DEFAULT_CHECKPOINT.with_suffix(".md").read_text()
    for needle in ("model/recipes/default.json", "tiny", "synthetic", "MIT"):
        assert needle in card


def test_model_card_totals_are_the_shipped_files():
    """The card's budget line is written by hand: it must say what default.json records."""
    card = DEFAULT_CHECKPOINT.with_suffix(".md").read_text()
    summary = json.loads(CARD.read_text())
    budget = re.search(r"\*\*Training budget:\*\*(.*?)\n- \*\*", card, re.S).group(1)
    budget = " ".join(budget.split())
    figures = [f"{len(summary['stages'])} shipped stages", f"{summary['steps']:,} steps",
               f"{summary['pairs_seen']:,} synthetic pairs",
               f"{summary['unique_pairs']:,} of them distinct",
               f"{summary['train_seconds']:,} s of steps ({summary['train_seconds'] / 3600:.1f} h)"]
    for figure in figures:
        assert figure in budget, (figure, budget)
    size = f"{DEFAULT_CHECKPOINT.stat().st_size / 1e6:.1f} MB"
    assert f"fp16 storage, {size}" in card


def test_model_card_links_its_history():
    card = DEFAULT_CHECKPOINT.with_suffix(".md").read_text()
    links = re.findall(r"\]\(([^)]+\.md)\)", card)
    assert links, "the card links no history"
    for link in links:
        history = DEFAULT_CHECKPOINT.parent / link
        assert history.is_file(), link
        assert "Stage 1" in history.read_text()


@pytest.mark.slow
def test_default_is_trained_not_noise_on_held_out_synthetic_scenes():
    """EPE well below a per-scene constant guess (the GT median) and a random network."""
    from model import build_model
    from model.data.evalsets import synthetic_pairs
    from model.metrics import MetricAccumulator

    trained = Predictor(load_model(), device="cpu")
    random = Predictor(build_model("tiny"), device="cpu")
    acc = {"trained": MetricAccumulator(), "constant": MetricAccumulator(),
           "random": MetricAccumulator()}
    for pair in synthetic_pairs(4, 192, 384, start=99):
        gt = pair.disparity
        acc["trained"].add(trained.predict(pair.left, pair.right).disparity, gt)
        acc["random"].add(random.predict(pair.left, pair.right).disparity, gt)
        acc["constant"].add(np.full_like(gt, np.median(gt[np.isfinite(gt)])), gt)
    epe = {k: a.aggregate("pixel")["epe"] for k, a in acc.items()}
    assert epe["trained"] < 0.8 * epe["constant"], epe
    assert epe["trained"] < 0.5 * epe["random"], epe
