"""Training leaves nothing behind in the temporary folder (SB3's default logger made a
/tmp/SB3-<date> folder per learn() call)."""
from __future__ import annotations

import tempfile


def test_training_creates_no_folder_in_the_temporary_directory(tmp_path, monkeypatch):
    from beliefcert.learning.train import train

    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    train("lightdark", steps=60, seed=1, out=tmp_path / "m.pt", work_dir=tmp_path / "w",
          progress=False, learning_starts=20, train_particles=100, obs_particles=8,
          head_hidden=(8,), enc_hidden=(8,), latent=4, buffer_size=100, batch_size=8,
          eval_every=0, checkpoint_every=0, env_overrides={"dt": 0.1})
    assert (tmp_path / "m.pt").is_file()
    assert [p.name for p in scratch.iterdir() if p.name.startswith("SB3-")] == []
