"""The output folder contract of `mpsflow run` (issue: foundation, point 3)."""
import json
import subprocess
import sys
import tomllib
import xml.etree.ElementTree as ET

import meshio
import numpy as np

import mpsflow


def test_cli_run_writes_every_file(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "mpsflow", "run", "dam_break_2d", "--out", str(out), "--quiet",
                        "--set", "time.end=0.03", "--set", "particles.spacing=0.00584", "--set", "output.interval=0.01"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    names = {p.name for p in out.iterdir()}
    for f in ("case.toml", "particles.pvd", "particles_00000.vtu", "probes.csv", "summary.json",
              "validation_front.png", "snapshot.png"):
        assert f in names
    assert "animation.mp4" in names or "animation.gif" in names
    resolved = tomllib.loads((out / "case.toml").read_text())
    assert resolved["time"]["end"] == 0.03 and resolved["solver"]["relaxation"] == 0.2  # defaults filled in
    s = json.loads((out / "summary.json").read_text())
    for k in ("dim", "particles", "steps", "simulated_time", "wall_seconds", "particle_steps_per_s",
              "ppe_iterations_mean", "ppe_iterations_max", "max_courant"):
        assert k in s
    assert s["particles"]["fluid"] == 25 * 50
    frames = [d.get("file") for d in ET.parse(out / "particles.pvd").getroot().iter("DataSet")]
    assert len(frames) == 4 and all((out / f).is_file() for f in frames)
    m = meshio.read(out / frames[-1])
    for field in ("velocity", "pressure", "number_density", "kind", "free_surface", "id"):
        assert field in m.point_data
    assert set(np.unique(m.point_data["kind"])) == {0, 1, 2}
    head = (out / "probes.csv").read_text().splitlines()[0].split(",")
    assert head == ["time", "front", "S1", "S2", "H1"]
    # re-running into the same folder is refused; --force replaces our files
    r2 = subprocess.run([sys.executable, "-m", "mpsflow", "run", "dam_break_2d", "--out", str(out), "--quiet",
                         "--set", "time.end=0.01"], capture_output=True, text=True)
    assert r2.returncode == 2 and "not empty" in r2.stderr


def test_python_api_returns_arrays_and_probes():
    case = mpsflow.load_case("hydrostatic_2d", {"time.end": 0.01, "particles.spacing": 0.025,
                                                "output.progress": False})
    res = mpsflow.run(case)
    assert res.pos.shape[1] == 2 and res.pressure.shape[0] == res.pos.shape[0]
    assert len(res.probes["time"]) == res.summary["steps"] + 1
    assert set(res.probes) == {"time", "bottom", "mid_depth"}


def test_animation_has_one_frame_per_output_and_shows_the_particles(tmp_path, monkeypatch):
    """io.movie.write_animation (the background drawn once, the particles blitted on it): an MP4
    with one frame per output frame, each showing the particles where they are (the frame of a
    block at the left and of one at the right differ there), and the GIF fallback without ffmpeg."""
    import imageio_ffmpeg
    from PIL import Image

    from mpsflow.io.movie import write_animation

    g = np.stack(np.meshgrid(np.linspace(0, 0.2, 20), np.linspace(0, 0.2, 20)), -1).reshape(-1, 2)
    frames = [(0.0, g, g[:, 1] * 1e4, None), (0.1, g + [0.8, 0.0], g[:, 1] * 1e4, None),
              (0.2, g + [0.4, 0.0], g[:, 1] * 1e4, None)]
    path = write_animation(frames, tmp_path, title="t")
    assert path.name == "animation.mp4"
    r = imageio_ffmpeg.read_frames(str(path))
    meta = next(r)
    w, h = meta["size"]
    imgs = [np.frombuffer(f, np.uint8).reshape(h, w, 3).astype(int) for f in r]
    assert len(imgs) == 3
    left, right = imgs[0][:, : w // 3].sum(), imgs[0][:, w // 3: 2 * w // 3].sum()
    left1, right1 = imgs[1][:, : w // 3].sum(), imgs[1][:, w // 3: 2 * w // 3].sum()
    # the first frame has its block (darker than the white background) on the left, the second not
    assert left < left1 and abs(right - right1) < abs(left - left1)

    def no_ffmpeg():
        raise RuntimeError("no ffmpeg here")

    monkeypatch.setattr(imageio_ffmpeg, "get_ffmpeg_exe", no_ffmpeg)
    gif = write_animation(frames, tmp_path / "", stem="fallback")
    assert gif.name == "fallback.gif"
    with Image.open(gif) as im:
        assert im.n_frames == 3
