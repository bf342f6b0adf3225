"""envs.view: tiling of labelled camera images into one sheet (the env part needs envs.make)."""

import numpy as np

from envs.view import LABEL_HEIGHT, tile_images


def test_tile_images_places_every_tile_under_its_label():
    h, w = 6, 8
    tiles = [(np.full((h, w, 3), 20 * (i + 1), np.uint8), f"cam{i}") for i in range(5)]
    sheet = np.asarray(tile_images(tiles, columns=2))
    assert sheet.shape == (3 * (h + LABEL_HEIGHT), 2 * w, 3)
    for i in range(5):
        r, c = divmod(i, 2)
        y, x = r * (h + LABEL_HEIGHT) + LABEL_HEIGHT, c * w
        assert np.all(sheet[y : y + h, x : x + w] == 20 * (i + 1)), i
    # The unused sixth cell stays white.
    assert np.all(sheet[2 * (h + LABEL_HEIGHT) + LABEL_HEIGHT :, w:] == 255)
