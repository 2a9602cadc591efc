"""Progress written to a file is plain lines (a bar on a terminal): the line reporter's counts against the work
done, Lightning's line bar on a real Trainer, and commands run with their output in a file."""
import io
import os
import re
import subprocess
import sys

import pytest
from tqdm import tqdm

from bev2pr.errors import Bev2prError
from bev2pr.utils.lightning_progress import LineProgressBar
from bev2pr.utils.progress import PROGRESS_ENV, LineProgress, clock, on_terminal, progress_bar
from helpers import ROOT, SIZE

LINE = re.compile(r"^work: (\d+)/(\d+) img \((\d+)%\), \d\d:\d\d elapsed(, \d\d:\d\d left)?, [\d.]+ (img/s|s/img)$")


def test_line_progress_writes_a_line_each_tenth_and_none_twice():
    out = io.StringIO()
    bar = LineProgress(total=40, desc="work", unit="img", file=out)
    for _ in range(40):
        bar.update()
    bar.close()
    bar.close()
    lines = out.getvalue().splitlines()
    counts = [int(LINE.match(line).group(1)) for line in lines]
    assert counts == list(range(4, 41, 4))  # each tenth of 40, the last once
    for line, n in zip(lines, counts):
        assert LINE.match(line).group(3) == str(round(100 * n / 40))
    assert "left" not in lines[-1] and "left" in lines[0]


def test_line_progress_iterates_and_writes_the_end_of_an_unfinished_job():
    out = io.StringIO()
    assert list(LineProgress(range(3), desc="work", unit="img", file=out)) == [0, 1, 2]
    assert [int(LINE.match(x).group(1)) for x in out.getvalue().splitlines()] == [1, 2, 3]  # 3 items: each a third
    out = io.StringIO()
    with LineProgress(total=100, desc="work", unit="img", file=out) as bar:
        bar.update(5)  # stopped before the first tenth: the close says where it stopped
    assert LINE.match(out.getvalue().strip()).group(1) == "5"
    out = io.StringIO()
    LineProgress(total=3, desc="work", file=out, disable=True).update(3)
    assert out.getvalue() == ""


def test_line_progress_without_total_writes_by_time():
    out = io.StringIO()
    bar = LineProgress(desc="work", unit="img", interval=0.0, file=out)
    bar.update(2)
    bar.set_postfix_str("loss 0.5")
    bar.update(3)
    bar.close()
    assert [x.split(",")[0] for x in out.getvalue().splitlines()] == ["work: 2 img", "work: 5 img"]
    assert out.getvalue().splitlines()[-1].endswith("loss 0.5")


def test_clock_reads_as_tqdms():
    assert [clock(s) for s in (0, 59.6, 61, 3600 + 62)] == ["00:00", "01:00", "01:01", "1:01:02"]


def test_the_environment_chooses_bar_or_lines(monkeypatch):
    monkeypatch.setenv(PROGRESS_ENV, "lines")
    assert not on_terminal() and isinstance(progress_bar(total=3), LineProgress)
    monkeypatch.setenv(PROGRESS_ENV, "bar")
    bar = progress_bar(total=3, file=io.StringIO())
    assert on_terminal() and isinstance(bar, tqdm)
    bar.close()
    monkeypatch.setenv(PROGRESS_ENV, "auto")
    assert not on_terminal()  # pytest captures stdout: not a terminal
    monkeypatch.setenv(PROGRESS_ENV, "bars")
    with pytest.raises(Bev2prError, match="BEV2PR_PROGRESS='bars': valid values are auto, bar, lines"):
        on_terminal()


def test_line_progress_bar_on_a_trainer():
    import lightning as L
    from lightning.pytorch.demos.boring_classes import BoringModel

    out = io.StringIO()
    trainer = L.Trainer(max_epochs=2, limit_train_batches=5, limit_val_batches=2, logger=False,
                        enable_checkpointing=False, enable_model_summary=False,
                        callbacks=[LineProgressBar(every_n_steps=2, file=out)])
    trainer.fit(BoringModel())
    trainer.validate(BoringModel(), verbose=False)
    lines = out.getvalue().splitlines()
    steps = [re.match(r"Epoch (\d)/2(?: done)?: (\d)/5 steps", x).groups() for x in lines[:-1]]
    assert steps == [("1", "2"), ("1", "4"), ("1", "5"), ("2", "2"), ("2", "4"), ("2", "5")]
    assert all("done" in lines[i] for i in (2, 5)) and "s/step" in lines[2]
    assert re.match(r"Validation done: 2/2 batches, .* s/batch(,|$)", lines[-1])
    with pytest.raises(ValueError, match="every_n_steps must be an integer ≥ 0, got -1"):
        LineProgressBar(every_n_steps=-1)


def _run_to_file(args, tmp_path, name):
    log = tmp_path / f"{name}.log"
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    env.pop(PROGRESS_ENV, None)
    with open(log, "w") as f:
        subprocess.run([sys.executable, "-m", "bev2pr", *args], stdout=f, stderr=subprocess.STDOUT, env=env,
                       cwd=tmp_path, check=True, timeout=600)
    return log.read_text()


@pytest.mark.slow
def test_commands_with_output_in_a_file_write_plain_lines(tiny_root, tmp_path):
    text = _run_to_file(["synth", "--out", str(tmp_path / "town"), "--scenes", "2", "--frames", "10",
                         "--image-size", "64x36"], tmp_path, "synth")
    assert "\r" not in text
    rendering = [x for x in text.splitlines() if x.startswith("bev2pr synth: rendering: ")]
    assert len(rendering) == 10 and rendering[-1].startswith("bev2pr synth: rendering: 20/20 img (100%)")
    assert any(x.startswith("bev2pr synth: planning the town") for x in text.splitlines())

    text = _run_to_file(["bev", "fit", "--config", str(ROOT / "configs/synthetic/bev_pretrain.yaml"),
                         f"--data.dataroot={tiny_root}", f"--data.index_dir={tmp_path / 'index'}",
                         f"--data.transform.size=[{SIZE[0]}, {SIZE[1]}]", "--data.num_workers=0",
                         "--data.batch_size=2", "--data.cache_dir=null", "--model.context_channels=8",
                         "--model.encoder_channels=[8, 8, 16]", "--model.pictures=0", "--trainer.max_epochs=2",
                         "--trainer.limit_train_batches=2", "--trainer.limit_val_batches=1",
                         f"--trainer.logger.init_args.save_dir={tmp_path / 'runs'}"], tmp_path, "bev")
    assert "\r" not in text  # no bar frames
    done = [x for x in text.splitlines() if re.match(r"Epoch \d/2 done: 2/2 steps, ", x)]
    assert len(done) == 2 and "val/miou" in done[-1]
    assert len(text) < 20_000, text
