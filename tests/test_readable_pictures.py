"""Pictures a person can read: one bar scale per picture, labels of 11 px or more as shown, names wrapped not cut."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from pwconvert.explain.pictures import CARD_WIDTH, _font, prototype_sheet, similarity_bars, wrap_text
from pwconvert.explain.views import chart_scale, state_chart
from pwconvert.runtime import Explanation, Prototype

LABELS = ["cart position", "pole angular velocity"]


def _bar_length(chart: Image.Image, row: int) -> int:
    """Coloured (bar) pixels across one row of a chart."""
    pixels = np.asarray(chart.convert("RGB")).astype(int)
    blue = (pixels[..., 2] > 150) & (pixels[..., 0] < 100)
    rows = np.flatnonzero(blue.any(axis=1))
    bands = np.split(rows, np.flatnonzero(np.diff(rows) > 1) + 1)
    return int(blue[bands[row][len(bands[row]) // 2]].sum())


def test_charts_of_one_picture_share_one_scale() -> None:
    small, large = np.array([0.5, 1.0]), np.array([0.5, 2.0])
    scale = chart_scale([small, large])
    assert scale == 2.0
    shared = [state_chart(s, "t", LABELS, scale=scale) for s in (small, large)]
    assert _bar_length(shared[0], 0) == _bar_length(shared[1], 0)  # the same 0.5, the same bar
    own = [state_chart(s, "t", LABELS) for s in (small, large)]
    assert _bar_length(own[0], 0) > _bar_length(own[1], 0)  # each scaled to its own max: not comparable


def test_a_value_beyond_the_scale_is_drawn_to_the_edge_not_past_it() -> None:
    within, beyond = state_chart(np.array([1.0, 0.1]), "t", LABELS, scale=1.0), state_chart(np.array([3.0, 0.1]), "t", LABELS, scale=1.0)
    assert within.size == beyond.size
    assert _bar_length(within, 0) - 1 <= _bar_length(beyond, 0) <= _bar_length(within, 0)  # to the edge (the arrow takes its last column)


def _tallest_text(image: Image.Image, x0: int, x1: int) -> int:
    """The tallest run of rows with dark pixels between columns x0 and x1 (one line of text, in pixels)."""
    rows = np.flatnonzero((np.asarray(image.convert("L"))[:, x0:x1] < 128).any(axis=1))
    bands = np.split(rows, np.flatnonzero(np.diff(rows) > 1) + 1)
    return max(len(b) for b in bands)


def test_sheet_labels_are_drawn_at_the_size_they_are_shown() -> None:
    """A chart drawn at the sheet's card width keeps 11 px labels in the sheet; a full-size chart shrunk there did not."""
    state, labels = np.array([0.3, -0.2]), ["Ay", "Ay"]
    for chart, readable in ((state_chart(state, "", labels, width=CARD_WIDTH), True), (state_chart(state, "", labels), False)):
        sheet = prototype_sheet("t", ["a"], [(0, "p", 1.0, chart)])
        card = sheet.crop((180, 50, 180 + CARD_WIDTH, 50 + round(chart.height * CARD_WIDTH / chart.width)))
        assert (_tallest_text(card, 4, 40) >= 11) == readable


def test_long_names_are_wrapped_not_cut() -> None:
    draw = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    name = "descending fast towards the pad with both legs still up"
    lines = wrap_text(draw, name, _font(13), 150)
    assert len(lines) > 1 and " ".join(lines) == name

    def why(names: list[str]) -> Explanation:
        protos = tuple(Prototype(i, n, i, f"a{i}", 1.0, None, None) for i, n in enumerate(names))
        return Explanation(0, np.zeros(2), np.array([2.0, 1.0]), np.array([2.0, 1.0]), protos, protos[0], (protos[0],), "a0", 1.0, False)

    short, long = similarity_bars(why(["left", "right"]), 480, 11.5), similarity_bars(why([name, "right"]), 480, 11.5)
    assert long.height > short.height  # the long name took a second line


def test_prototype_pictures_show_the_frames_before_and_after_from_one_replay(tmp_path) -> None:
    import yaml
    from conftest import EXAMPLE_MANIFEST

    from pwconvert.explain.views import MOTION, prototype_image
    from pwconvert.manifest import EnvSpec, load_manifest
    from pwconvert.pipeline.collect import run_episodes
    from pwconvert.pipeline.frames import replay_frame, replay_frames
    from pwconvert.pipeline.select import select_prototypes
    from pwconvert.spaces import ActionSpace, ObservationSpace

    spec = EnvSpec("CartPole-v1")
    data = run_episodes(spec, lambda obs: ((obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64), {"latents": obs, "outputs": obs[:, 2:4]}), seed=0, episodes=2, num_envs=2)
    row = int(np.flatnonzero((data.episode == 1) & (data.step == 4))[0])
    frames = replay_frames(spec, data, row, (-6, -3, 0, 3))
    assert sorted(frames) == [-3, 0, 3]  # 6 steps before step 4 is outside the episode
    for k, frame in frames.items():
        np.testing.assert_array_equal(frame, replay_frame(spec, data, row + k))
    raw = yaml.safe_load(EXAMPLE_MANIFEST.read_text())
    raw["actions"][0]["prototypes"] = [{"name": "here", "weight": 1.0, "state": {"index": row}}]
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(raw))
    manifest = load_manifest(tmp_path / "m.yaml")
    obs = ObservationSpace((4,), np.full(4, -np.inf, np.float32), np.full(4, np.inf, np.float32))
    proto = select_prototypes(manifest, data, np.arange(len(data)), ActionSpace("discrete", 2), obs)[0]
    still = replay_frame(spec, data, row)
    picture = prototype_image(proto, manifest, data, renders=True, action_name="push left")
    assert len(MOTION) > 1 and picture.height > still.shape[0] + state_chart(proto.state, "t", LABELS).height  # a strip below the frame
    left = (picture.width - still.shape[1]) // 2  # centred above the wider chart
    top = np.asarray(picture)[: still.shape[0], left: left + still.shape[1]]
    np.testing.assert_array_equal(top, still)  # the state's own frame first
