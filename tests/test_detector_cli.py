import json

import pytest

from app.cli import main
from core.detector.toydata import make_stick_singles


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return make_stick_singles(tmp_path_factory.mktemp("cli"), 12, seed=4, size=48)


def test_train_eval_detect(tmp_path, data, capsys):
    model = tmp_path / "m.pt"
    rc = main(["train", "--data", str(data), "--epochs", "1", "--out", str(model), "--input-size", "32",
               "--batch-size", "4", "--threads", "1", "--quiet", "--export", str(tmp_path / "small.pt")])
    assert rc == 0 and model.is_file() and (tmp_path / "small.pt").is_file()
    out = capsys.readouterr().out
    assert out.startswith("epoch 1: loss") and json.loads(out[out.index("{"):])["epochs_done"] == 1
    rc = main(["eval", "--model", str(tmp_path / "small.pt"), "--data", str(data), "--plot", str(tmp_path / "p.png"),
               "--json", str(tmp_path / "e.json"), "--threads", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "PCK@0.2" in out and "easy" in out and "hard" in out
    summary = json.loads((tmp_path / "e.json").read_text())
    assert set(summary["groups"]) == {"all", "easy", "hard"} and (tmp_path / "p.png").stat().st_size > 1000
    images = sorted((data / "images").glob("*.jpg"))[:2]
    rc = main(["detect", "--model", str(model), *map(str, images), "--out", str(tmp_path / "det")])
    assert rc == 0
    res = json.loads((tmp_path / "det" / f"{images[0].stem}.json").read_text())
    assert len(res["keypoints"]) == 21 and len(res["confidence"]) == 21
    assert (tmp_path / "det" / f"{images[1].stem}.jpg").is_file()


def test_bad_input_gives_one_clear_line(tmp_path, data, capsys):
    model = tmp_path / "m.pt"
    main(["train", "--data", str(data), "--epochs", "1", "--out", str(model), "--input-size", "32",
          "--batch-size", "4", "--threads", "1", "--quiet"])
    capsys.readouterr()
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"\xff\xd8\xff garbage")
    assert main(["detect", "--model", str(model), str(bad), "--out", str(tmp_path / "d")]) == 1
    assert "broken.jpg" in capsys.readouterr().err
    img = sorted((data / "images").glob("*.jpg"))[0]
    assert main(["detect", "--model", str(model), str(img), "--box", "900,900,10", "--out", str(tmp_path / "d")]) == 1
    assert "outside" in capsys.readouterr().err
    notckpt = tmp_path / "notes.pt"
    notckpt.write_text("hello")
    assert main(["eval", "--model", str(notckpt), "--data", str(data)]) == 1
    assert "notes.pt" in capsys.readouterr().err
    assert main(["train", "--data", str(data), "--epochs", "2", "--out", str(model), "--arch", "paper",
                 "--resume", "--quiet"]) == 1
    assert "architecture" in capsys.readouterr().err
