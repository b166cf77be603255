"""Which image pairs to match: image retrieval with a bag of visual words learned from the
capture's own SIFT descriptors (no vocabulary file to download), so that matching grows as
n·k instead of n² on large sets.

Words are the centres of a k-means on a fixed sample of descriptors; an image is its tf-idf
weighted, L2-normalised histogram of words (Sivic & Zisserman 2003, the scheme of COLMAP's
vocabulary tree, flat); each image is paired with the `neighbours` images whose histograms are
most similar (cosine). Everything is seeded: the same descriptors give the same pairs.
"""

from __future__ import annotations

import numpy as np


def kmeans(x: np.ndarray, k: int, iterations: int = 8, seed: int = 0) -> np.ndarray:
    """Centres (k, d) of Lloyd's k-means on the rows of x, started from k distinct rows drawn with
    `seed`; an empty cluster keeps its previous centre."""
    x = np.asarray(x, np.float32)
    k = min(k, len(x))
    rng = np.random.default_rng(seed)
    centres = x[rng.choice(len(x), size=k, replace=False)].copy()
    for _ in range(iterations):
        labels = assign(x, centres)
        sums = np.zeros_like(centres)
        np.add.at(sums, labels, x)
        counts = np.bincount(labels, minlength=k)
        filled = counts > 0
        centres[filled] = sums[filled] / counts[filled, None]
    return centres


def assign(x: np.ndarray, centres: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """Index of the nearest centre (squared Euclidean distance) of each row of x."""
    x = np.asarray(x, np.float32)
    c2 = (centres * centres).sum(axis=1)
    out = np.empty(len(x), np.int64)
    for a in range(0, len(x), chunk):
        block = x[a:a + chunk]
        out[a:a + chunk] = np.argmin(c2[None, :] - 2.0 * block @ centres.T, axis=1)
    return out


def image_vectors(descriptors: list[np.ndarray], words: int = 256, sample: int = 30_000,
                  seed: int = 0) -> np.ndarray:
    """One tf-idf vector (n_images, words), L2-normalised, per image's descriptors."""
    n = len(descriptors)
    rng = np.random.default_rng(seed)
    pool = np.concatenate([np.asarray(d, np.float32) for d in descriptors if len(d)])
    if len(pool) > sample:
        pool = pool[np.sort(rng.choice(len(pool), size=sample, replace=False))]
    centres = kmeans(pool, words, seed=seed)
    hist = np.zeros((n, len(centres)), np.float64)
    for i, d in enumerate(descriptors):
        if len(d):
            hist[i] = np.bincount(assign(d, centres), minlength=len(centres))
    df = (hist > 0).sum(axis=0)
    idf = np.log(n / np.maximum(df, 1))
    v = (hist / np.maximum(hist.sum(axis=1, keepdims=True), 1)) * idf[None, :]
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)


def retrieval_pairs(descriptors: list[np.ndarray], neighbours: int, words: int = 256,
                    seed: int = 0) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, sorted: each image with its `neighbours` most similar others (and the
    pair kept when either image picked the other). Fewer images than neighbours + 1: all pairs."""
    n = len(descriptors)
    if n <= neighbours + 1:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    v = image_vectors(descriptors, words, seed=seed)
    sim = v @ v.T
    np.fill_diagonal(sim, -np.inf)
    pairs = set()
    for i in range(n):
        # ties broken by index: a stable sort of the negated similarities
        for j in np.argsort(-sim[i], kind="stable")[:neighbours]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)
