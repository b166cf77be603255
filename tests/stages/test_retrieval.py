"""Image retrieval for pair selection (stages/retrieval.py): k-means and the tf-idf pairs on
descriptors built so that the expected answer is known."""

from __future__ import annotations

import numpy as np

from stages.retrieval import assign, image_vectors, kmeans, retrieval_pairs


def test_kmeans_finds_two_separated_clusters_and_assigns_to_the_nearest():
    rng = np.random.default_rng(0)
    a = rng.normal(0.0, 1.0, (200, 4)) + [10, 0, 0, 0]
    b = rng.normal(0.0, 1.0, (200, 4)) - [10, 0, 0, 0]
    centres = kmeans(np.concatenate([a, b]), 2, seed=3)
    assert sorted(np.round(centres[:, 0]).tolist()) == [-10.0, 10.0]
    labels = assign(np.array([[9.0, 0, 0, 0], [-11.0, 0, 0, 0]]), centres)
    assert labels[0] != labels[1] and centres[labels[0], 0] > 0
    assert assign(np.zeros((0, 4)), centres).shape == (0,)


def _scene_descriptors(n_places=4, per_place=3, seed=0):
    """Images of `n_places` places, `per_place` images each: an image's descriptors are noisy
    copies of its place's 40 landmark descriptors plus 20 of its own."""
    rng = np.random.default_rng(seed)
    places = [rng.integers(0, 256, (40, 128)) for _ in range(n_places)]
    out, place_of = [], []
    for p, marks in enumerate(places):
        for _ in range(per_place):
            d = np.concatenate([marks + rng.integers(-3, 4, marks.shape), rng.integers(0, 256, (20, 128))])
            out.append(np.clip(d, 0, 255).astype(np.uint8))
            place_of.append(p)
    return out, place_of


def test_retrieval_pairs_images_of_the_same_place():
    descriptors, place_of = _scene_descriptors()
    pairs = retrieval_pairs(descriptors, neighbours=2, words=64)
    same = {(i, j) for i in range(12) for j in range(i + 1, 12) if place_of[i] == place_of[j]}
    assert set(pairs) == same  # each image's 2 nearest are the other two of its place
    assert pairs == sorted(pairs) and all(i < j for i, j in pairs)
    assert retrieval_pairs(descriptors, neighbours=2, words=64) == pairs  # seeded: the same pairs
    v = image_vectors(descriptors, words=64)
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0)


def test_few_images_are_matched_exhaustively():
    descriptors, _ = _scene_descriptors(n_places=1, per_place=3)
    assert retrieval_pairs(descriptors, neighbours=5) == [(0, 1), (0, 2), (1, 2)]
    assert retrieval_pairs([], neighbours=3) == []
