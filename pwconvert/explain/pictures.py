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


def _fit(draw: ImageDraw.ImageDraw, text: str, font, width: int) -> str:
    """`text`, shortened with an ellipsis to fit `width` pixels."""
    if draw.textlength(text, font=font) <= width:
        return text
    while text and draw.textlength(text + "...", font=font) > width:
        text = text[:-1]
    return text + "..."


def prototype_sheet(title: str, actions: Sequence[str], prototypes: Sequence[tuple[int, str, float, Image.Image]]) -> Image.Image:
    """One row per action; per prototype its picture, its name and W' (prototypes are (action, name, weight, image))."""
    label_width, gap, caption = 180, 16, 44
    cards = [(action, name, weight, thumbnail(image, CARD_WIDTH)) for action, name, weight, image in prototypes]
    rows = [[card for card in cards if card[0] == i] for i in range(len(actions))]
    row_heights = [max((thumb.height for *_, thumb in row), default=40) + caption for row in rows]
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
        for _, name, weight, thumb in row:
            sheet.paste(thumb, (x, y))
            draw.text((x, y + thumb.height + 4), _fit(draw, name, _font(14), CARD_WIDTH), fill=INK, font=_font(14))
            draw.text((x, y + thumb.height + 22), f"W' {weight:+g}", fill=POSITIVE if weight >= 0 else NEGATIVE, font=_font(13))
            x += CARD_WIDTH + gap
        y += row_height + gap
    return sheet


def similarity_bars(why: Explanation, width: int, max_similarity: float, highlight: Sequence[Prototype] = ()) -> Image.Image:
    """One bar per prototype: its similarity (length) and the sign of its contribution W' * sim (colour)."""
    row, left, right = 22, int(width * 0.45), 110
    image = Image.new("RGB", (width, row * len(why.prototypes) + 8), "white")
    draw = ImageDraw.Draw(image)
    font = _font(13)
    span = width - left - right
    chosen = {p.index for p in highlight}
    for proto in why.prototypes:
        y = 4 + proto.index * row
        sim, contribution = float(why.similarities[proto.index]), float(why.contributions[proto.index])
        label = _fit(draw, f"{proto.name} -> {proto.action_name}", font, left - 10)
        draw.text((6, y + 3), label, fill=INK if proto.index in chosen else MUTED, font=font)
        length = max(1, round(span * min(sim, max_similarity) / max_similarity))
        draw.rectangle([left, y + 3, left + length, y + row - 4], fill=POSITIVE if contribution >= 0 else NEGATIVE, outline=INK if proto.index in chosen else None)
        draw.text((left + span + 8, y + 3), f"{sim:5.2f}  ({contribution:+.2f})", fill=INK, font=font)
    return image


def explanation_picture(why: Explanation, state_view: Image.Image, max_similarity: float, top: int = 3) -> Image.Image:
    """The state beside its most similar prototypes (with their similarities), and the bars of every prototype."""
    gap = 16
    nearest = sorted(why.prototypes, key=lambda p: -float(why.similarities[p.index]))[:top]
    cards = [(thumbnail(Image.open(p.image), CARD_WIDTH), p) for p in nearest]
    view = thumbnail(state_view, CARD_WIDTH + 60)
    top_height = max([view.height, *(c.height for c, _ in cards)]) + 50
    width = max(view.width + len(cards) * (CARD_WIDTH + gap) + 3 * gap, 720)
    bars = similarity_bars(why, width - 2 * gap, max_similarity, why.deciding)
    header = 64 if why.unfamiliar else 44
    picture = Image.new("RGB", (width, header + top_height + bars.height + gap), "white")
    draw = ImageDraw.Draw(picture)
    deciding = ", ".join(f"'{p.name}'" for p in why.deciding)
    draw.text((gap, 12), _fit(draw, f"action: {why.action_name}  -  decided by {deciding}", _font(18), width - 2 * gap), fill=INK, font=_font(18))
    if why.unfamiliar:
        draw.text((gap, 38), f"unfamiliar state: familiarity {why.familiarity:.2f} is below the calibrated threshold", fill=NEGATIVE, font=_font(15))
    y = header
    picture.paste(view, (gap, y))
    draw.text((gap, y + view.height + 4), "this state", fill=INK, font=_font(14))
    x = gap + view.width + 2 * gap
    for card, proto in cards:
        picture.paste(card, (x, y))
        draw.text((x, y + card.height + 4), _fit(draw, proto.name, _font(14), CARD_WIDTH), fill=INK, font=_font(14))
        draw.text((x, y + card.height + 22), f"similarity {float(why.similarities[proto.index]):.2f}", fill=MUTED, font=_font(13))
        x += CARD_WIDTH + gap
    picture.paste(bars, (gap, header + top_height))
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
