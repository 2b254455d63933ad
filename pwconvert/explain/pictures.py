"""The pictures that make a bundle understandable: the prototype sheet, a local explanation, replay frames.

Global explanation (the paper's Figure 3): per action, each prototype's picture, name and weight.
Local explanation (its Figure 1): the state beside its most similar prototypes, and one bar per prototype.
Pillow only: no plotting library, no display.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from pwconvert.runtime import Explanation, Prototype

CARD_WIDTH = 240
FRAME_WIDTH = 512
"""Width of a replay frame (the scene above the similarity bars): a multiple of explain.movie.ROW_ALIGN, so MP4s
need no padding."""
POSITIVE = "#1f77b4"
NEGATIVE = "#d62728"
INK = "#222222"
MUTED = "#666666"


@functools.cache  # a few sizes, each loaded once rather than for every text of every replay frame
def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def thumbnail(image: Image.Image, width: int) -> Image.Image:
    """`image` scaled to `width` pixels wide, aspect kept."""
    if image.width == width:
        return image.convert("RGB")
    height = max(1, round(image.height * width / image.width))
    return image.convert("RGB").resize((width, height), Image.LANCZOS)


def wrap_text(draw: ImageDraw.ImageDraw, text: str, font, width: int, lines: int = 3) -> list[str]:
    """`text` broken at spaces into at most `lines` lines of `width` pixels (the last shortened if it must be)."""
    out: list[str] = []
    for word in text.split():
        if out and draw.textlength(f"{out[-1]} {word}", font=font) <= width:
            out[-1] = f"{out[-1]} {word}"
        else:
            out.append(word)
    if len(out) > lines:
        out = [*out[:lines - 1], " ".join(out[lines - 1:])]
    return [_fit(draw, line, font, width) for line in out]


def _fit(draw: ImageDraw.ImageDraw, text: str, font, width: int) -> str:
    """`text`, shortened with an ellipsis to fit `width` pixels."""
    if draw.textlength(text, font=font) <= width:
        return text
    while text and draw.textlength(text + "...", font=font) > width:
        text = text[:-1]
    return text + "..."


def prototype_sheet(title: str, actions: Sequence[str], prototypes: Sequence[tuple[int, str, float | str, Image.Image]]) -> Image.Image:
    """One row per action; per prototype its picture, its name (wrapped, not cut) and W' or a caption of its own
    (prototypes are (action, name, weight or caption, image))."""
    label_width, gap, line = 180, 16, 18
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    cards = [(action, wrap_text(probe, name, _font(14), CARD_WIDTH), note, thumbnail(image, CARD_WIDTH)) for action, name, note, image in prototypes]
    rows = [[card for card in cards if card[0] == i] for i in range(len(actions))]

    def caption(note: float | str) -> list[str]:
        return [f"W' {note:+g}"] if not isinstance(note, str) else wrap_text(probe, note, _font(13), CARD_WIDTH)

    row_heights = [max((thumb.height + line * (len(name) + len(caption(note))) + 8 for _, name, note, thumb in row), default=40) for row in rows]
    width = label_width + max(len(row) for row in rows) * (CARD_WIDTH + gap) + gap
    height = 50 + sum(h + gap for h in row_heights)
    sheet = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(sheet)
    draw.text((gap, 14), _fit(draw, title, _font(20), width - 2 * gap), fill=INK, font=_font(20))
    y = 50
    for action, row, row_height in zip(actions, rows, row_heights):
        draw.line([(gap, y - gap // 2), (width - gap, y - gap // 2)], fill="#dddddd")
        draw.text((gap, y + 4), _fit(draw, action, _font(16), label_width - 2 * gap), fill=INK, font=_font(16))
        x = label_width
        for _, name, note, thumb in row:
            sheet.paste(thumb, (x, y))
            text_y = y + thumb.height + 4
            for text in name:
                draw.text((x, text_y), text, fill=INK, font=_font(14))
                text_y += line
            colour = MUTED if isinstance(note, str) else POSITIVE if note >= 0 else NEGATIVE
            for text in caption(note):
                draw.text((x, text_y), text, fill=colour, font=_font(13))
                text_y += line
            x += CARD_WIDTH + gap
        y += row_height + gap
    return sheet


def similarity_bars(why: Explanation, width: int, max_similarity: float, highlight: Sequence[Prototype] = ()) -> Image.Image:
    """One bar per prototype: its similarity (length, one scale for all: the largest possible similarity) and the sign
    of its contribution W' * sim (colour); names wrap onto a second line rather than being cut."""
    left, right, line = int(width * 0.45), 110, 17
    font = _font(13)
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    labels = [wrap_text(probe, f"{p.name} -> {p.action_name}", font, left - 10, lines=2) for p in why.prototypes]
    rows = [line * len(label) + 6 for label in labels]
    image = Image.new("RGB", (width, sum(rows) + 8), "white")
    draw = ImageDraw.Draw(image)
    span = width - left - right
    chosen = {p.index for p in highlight}
    y = 4
    for proto, label, row in zip(why.prototypes, labels, rows):
        sim, contribution = float(why.similarities[proto.index]), float(why.contributions[proto.index])
        for k, text in enumerate(label):
            draw.text((6, y + 3 + line * k), text, fill=INK if proto.index in chosen else MUTED, font=font)
        length = max(1, round(span * min(sim, max_similarity) / max_similarity))
        draw.rectangle([left, y + 3, left + length, y + min(row, 22) - 4], fill=POSITIVE if contribution >= 0 else NEGATIVE, outline=INK if proto.index in chosen else None)
        draw.text((left + span + 8, y + 3), f"{sim:5.2f}  ({contribution:+.2f})", fill=INK, font=font)
        y += row
    return image


def explanation_picture(why: Explanation, state_view: Image.Image, max_similarity: float, top: int = 3) -> Image.Image:
    """The state beside its most similar prototypes (with their similarities), and the bars of every prototype.

    Pictures are shown at their own size, two to a row, so that chart labels stay readable; `state_view` should be
    drawn at the scale of the prototypes' charts (views.chart_scale), so that bars compare across the picture.
    """
    gap = 16
    nearest = sorted(why.prototypes, key=lambda p: -float(why.similarities[p.index]))[:top]
    tiles = [(state_view.convert("RGB"), ["this state"], INK)]
    tiles += [(Image.open(p.image).convert("RGB"), [p.name, f"similarity {float(why.similarities[p.index]):.2f}"], MUTED) for p in nearest]
    column = max(tile.width for tile, _, _ in tiles)
    grid = [tiles[k:k + 2] for k in range(0, len(tiles), 2)]
    heights = [max(tile.height for tile, _, _ in row) + 50 for row in grid]
    width = max(2 * column + 3 * gap, 720)
    bars = similarity_bars(why, width - 2 * gap, max_similarity, why.deciding)
    header = 64 if why.unfamiliar else 44
    picture = Image.new("RGB", (width, header + sum(heights) + bars.height + gap), "white")
    draw = ImageDraw.Draw(picture)
    deciding = ", ".join(f"'{p.name}'" for p in why.deciding)
    draw.text((gap, 12), _fit(draw, f"action: {why.action_name}  -  decided by {deciding}", _font(18), width - 2 * gap), fill=INK, font=_font(18))
    if why.unfamiliar:
        draw.text((gap, 38), f"unfamiliar state: familiarity {why.familiarity:.2f} is below the calibrated threshold", fill=NEGATIVE, font=_font(15))
    y = header
    for row, height in zip(grid, heights):
        for k, (tile, (name, *rest), colour) in enumerate(row):
            x = gap + k * (column + gap)
            picture.paste(tile, (x, y))
            draw.text((x, y + tile.height + 4), _fit(draw, name, _font(14), column), fill=INK, font=_font(14))
            for text in rest:
                draw.text((x, y + tile.height + 22), text, fill=colour, font=_font(13))
        y += height
    picture.paste(bars, (gap, y))
    return picture


def episode_frame(frame: np.ndarray, why: Explanation, step: int, max_similarity: float, width: int = FRAME_WIDTH) -> Image.Image:
    """One frame of an episode replay: the rendered scene, the action taken and the similarity bars."""
    scene = thumbnail(Image.fromarray(frame), width)
    bars = similarity_bars(why, width, max_similarity, why.deciding)
    picture = Image.new("RGB", (width, scene.height + 30 + bars.height), "white")
    picture.paste(scene, (0, 0))
    draw = ImageDraw.Draw(picture)
    flag = "  UNFAMILIAR" if why.unfamiliar else ""
    draw.text((8, scene.height + 6), _fit(draw, f"step {step}: {why.action_name}{flag}", _font(15), width - 16), fill=NEGATIVE if why.unfamiliar else INK, font=_font(15))
    picture.paste(bars, (0, scene.height + 30))
    return picture


def max_similarity_of(eps: float) -> float:
    return math.log(1.0 / eps)
