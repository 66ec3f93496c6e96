import numpy as np

from tacvla.sim.video import compose_frame, render_episode_video


def test_video_round_trip(tmp_path):
    import av

    steps = 7
    frames = [
        (np.full((96, 96, 3), 10 * t, np.uint8), np.zeros((96, 96, 3), np.uint8))
        for t in range(steps)
    ]
    tactile = np.zeros((steps, 15, 8), np.float32)
    tactile[3:, 5:8, 2:5] = 80.0
    contact = tactile.reshape(steps, -1).max(axis=1) > 5
    path = render_episode_video(frames, tactile, contact, tmp_path / "ep.mp4")
    with av.open(str(path)) as container:
        decoded = list(container.decode(video=0))
    assert len(decoded) == steps
    first = compose_frame(frames[0], tactile[0], contact, 0)
    assert (decoded[0].height, decoded[0].width) == first.shape[:2]


def test_heatmap_shows_pressure():
    quiet = compose_frame([np.zeros((96, 96, 3), np.uint8)], np.zeros((15, 8)), [False], 0)
    pressed = compose_frame([np.zeros((96, 96, 3), np.uint8)], np.full((15, 8), 100.0), [True], 0)
    assert pressed.mean() > quiet.mean() + 20
