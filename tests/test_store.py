import json

import numpy as np
import pytest
import torch

from lit_safety.data.datamodule import SafetyDataModule
from lit_safety.data.embedding import embed
from lit_safety.data.labels import COLLISION, NORMAL, DataError
from lit_safety.data.scenarios import read_scenarios
from lit_safety.data.store import MANIFEST, PROGRESS, EmbeddingStore
from tests.conftest import TinyBackbone


def run(scenarios, backbone, root, **kw):
    return embed(scenarios, backbone, root, batch_frames=16, workers=0, progress=False, **kw)


def test_embed_writes_a_store_and_a_rerun_does_nothing(fake_root, tmp_path):
    root, spec = fake_root
    s = read_scenarios(root)
    store = run(s, TinyBackbone(), tmp_path)
    assert store.array.shape == (6 * spec.frames, 6, 4)
    m = store.manifest
    assert m["backbone"] == "tiny" and m["dataset_hash"] == s.content_hash()
    assert m["preprocessing"]["size"] == 16 and len(m["weights_hash"]) == 16
    again = TinyBackbone()
    run(s, again, tmp_path)
    assert again.calls == 0
    # row 7, camera 2 holds the mean colour of that very image, preprocessed
    expected = again.preprocess(s.load_image(7, s.cameras[2])).mean((1, 2)).numpy()
    np.testing.assert_allclose(store.array[7, 2, :3], expected, atol=2e-3)


def test_interrupted_embed_resumes_and_matches_a_clean_run(fake_root, tmp_path):
    root, spec = fake_root
    s = read_scenarios(root)
    with pytest.raises(KeyboardInterrupt):
        run(s, TinyBackbone(fail_after=3), tmp_path / "a")
    partial = tmp_path / "a" / "tiny"
    assert json.loads((partial / PROGRESS).read_text())["done"] == 48
    assert not (partial / MANIFEST).exists()
    with pytest.raises(DataError, match="unfinished"):
        EmbeddingStore(partial)
    resumed = TinyBackbone()
    a = run(s, resumed, tmp_path / "a")
    assert resumed.calls == int(np.ceil((6 * spec.frames - 48) / 16))
    b = run(s, TinyBackbone(), tmp_path / "b")
    np.testing.assert_array_equal(a.array, b.array)


def test_changed_dataset_is_detected(fake_root, tmp_path):
    root, _ = fake_root
    s = read_scenarios(root)
    store = run(s, TinyBackbone(), tmp_path)
    img = s.image_path(5, s.cameras[1])
    img.write_bytes(img.read_bytes() + b"\0")
    changed = read_scenarios(root)
    with pytest.raises(DataError, match="re-run `lit-safety embed`"):
        store.check_matches(changed)
    again = TinyBackbone()
    run(changed, again, tmp_path)
    assert again.calls > 0


def test_nan_embeddings_are_refused(fake_root, tmp_path):
    root, _ = fake_root
    with pytest.raises(DataError, match="NaN/Inf embeddings"):
        run(read_scenarios(root), TinyBackbone(nan=True), tmp_path)
    assert not (tmp_path / "tiny" / MANIFEST).exists()


def test_nan_in_a_store_on_disk_is_refused(fake_root, tmp_path):
    root, _ = fake_root
    store = run(read_scenarios(root), TinyBackbone(), tmp_path)
    arr = np.load(store.path / "embeddings.npy", mmap_mode="r+")
    arr[7, 2, 1] = np.inf
    arr.flush()
    with pytest.raises(DataError, match="frame row 7 holds NaN or Inf"):
        EmbeddingStore(store.path).load()


def test_corrupt_jpeg_during_embed_names_the_file(fake_root, tmp_path):
    root, _ = fake_root
    s = read_scenarios(root)
    path = s.image_path(9, s.cameras[2])
    path.write_bytes(path.read_bytes()[:60])
    with pytest.raises(DataError, match=f"{path.name}: corrupt or truncated"):
        run(s, TinyBackbone(), tmp_path)


def make_dm(root, store_root, **kw):
    dm = SafetyDataModule(str(root), ["tiny"], str(store_root), batch_size=4, **kw)
    dm.setup()
    return dm


def test_datamodule_batches_follow_the_labels(fake_root, tmp_path):
    root, spec = fake_root
    s = read_scenarios(root)
    store = run(s, TinyBackbone(), tmp_path)
    dm = make_dm(root, tmp_path)
    assert set(dm.splits) == {"train", "val", "test"}  # from the split files
    assert dm.segments.groupby("scenario").split.nunique().max() == 1
    batch = next(iter(dm.loader("val")))  # scoring batches: SCORING_BATCH, all 7 val segments
    n_val = len(dm.splits["val"])
    assert n_val == 7 and batch["embeddings"]["tiny"].shape == (n_val, 5, 6, 4)
    assert batch["controls"].shape == (n_val, 5, 2)
    assert [len(b["label"]) for b in dm.train_dataloader()][0] == 4  # training: batch_size
    first = dm.splits["val"].segments["first"].to_numpy()
    rows = first[:, None] + np.arange(5)
    np.testing.assert_array_equal(
        batch["embeddings"]["tiny"].numpy(), store.array[rows].astype(np.float32)
    )
    # each embedding's LayerNorm statistics, as nn.LayerNorm computes them
    emb = torch.from_numpy(store.array[rows].astype(np.float32))
    stats = batch["embedding_stats"]["tiny"]
    torch.testing.assert_close(stats[..., 0], emb.mean(-1))
    torch.testing.assert_close(stats[..., 1], 1 / torch.sqrt(emb.var(-1, correction=0) + 1e-5))
    np.testing.assert_allclose(
        batch["controls"][..., 0].numpy(), s.frames.frame.to_numpy()[rows] / 10, rtol=1e-6
    )
    assert (batch["state_safe"] == (batch["label"] != COLLISION)[:, None]).all()
    assert (batch["action_safe"] == (batch["label"] == NORMAL)[:, None]).all()
    assert all(t == "Town02" for t in batch["town"])
    n = sum(len(b["label"]) for b in dm.train_dataloader())
    assert n == len(dm.splits["train"])


def test_seeded_splits_and_ood_towns(fake_root, tmp_path):
    root, _ = fake_root
    for split in ("train", "val", "test"):
        (root / f"{split}.txt").unlink()
        (root / f"{split}_revised.txt").unlink()
    run(read_scenarios(root), TinyBackbone(), tmp_path)
    dm = make_dm(
        root, tmp_path, ood_towns=["Town03"], val_fraction=0.5, test_fraction=0.0, split_seed=3
    )
    seg = dm.segments
    assert (seg[seg.town == "Town03"].split == "ood_test").all()
    assert (seg[seg.town != "Town03"].split != "ood_test").all()
    assert seg.groupby("scenario").split.nunique().max() == 1
    again = make_dm(
        root, tmp_path, ood_towns=["Town03"], val_fraction=0.5, test_fraction=0.0, split_seed=3
    )
    assert (again.segments.split == seg.split).all()
    with pytest.raises(DataError, match="val split has no segments"):
        make_dm(root, tmp_path, val_fraction=0.0)


def test_stores_of_different_datasets_are_refused(fake_root, tmp_path):
    root, _ = fake_root
    run(read_scenarios(root), TinyBackbone("tiny"), tmp_path)
    img = next(root.glob("*/ego_vehicle/Camera_Front/*/*_001.jpg"))
    img.write_bytes(img.read_bytes() + b"\0")
    run(read_scenarios(root), TinyBackbone("tiny2"), tmp_path)
    dm = SafetyDataModule(str(root), ["tiny", "tiny2"], str(tmp_path))
    with pytest.raises(DataError, match="different datasets: .*tiny has dataset hash"):
        dm.setup()


class SlowBackbone(TinyBackbone):
    def forward(self, pixels):
        import time

        time.sleep(0.05)
        return super().forward(pixels)


def test_two_writers_on_one_store_never_leave_wrong_rows(fake_root, tmp_path, capsys):
    import threading
    import time

    root, _ = fake_root
    scenarios = read_scenarios(root)
    clean = run(scenarios, TinyBackbone(), tmp_path / "clean").load()
    first, second = SlowBackbone(), TinyBackbone()
    a = threading.Thread(target=run, args=(scenarios, first, tmp_path / "shared"))
    a.start()
    while first.calls < 2:  # the first writer is mid-way through the store
        time.sleep(0.01)
    b = threading.Thread(target=run, args=(scenarios, second, tmp_path / "shared"))
    b.start()
    a.join(), b.join()
    assert "waiting for another process writing the embedding store" in capsys.readouterr().out
    assert second.calls == 0  # it waited, then found the store current
    store = EmbeddingStore(tmp_path / "shared" / "tiny")
    torch.testing.assert_close(store.load(), clean)


def test_a_corrupt_jpeg_in_a_loader_worker_is_one_line_with_the_path_first(fake_root, tmp_path):
    root, _ = fake_root
    s = read_scenarios(root)
    path = s.image_path(9, s.cameras[2])
    path.write_bytes(path.read_bytes()[:60])
    with pytest.raises(DataError) as e:
        embed(s, TinyBackbone(), tmp_path, batch_frames=16, workers=1, progress=False)
    message = str(e.value)
    assert message.startswith(f"{path}: corrupt or truncated") and "\n" not in message


def test_shards_fill_one_store_and_the_last_one_completes_it(fake_root, tmp_path):
    root, spec = fake_root
    s = read_scenarios(root)
    whole = run(s, TinyBackbone(), tmp_path / "whole")
    n = len(s.frames)
    # shard 1 of 3 is killed mid-way and resumed; the others run once each, out of order
    with pytest.raises(KeyboardInterrupt):
        run(s, TinyBackbone(fail_after=1), tmp_path / "sharded", shard=(1, 3))
    assert run(s, TinyBackbone(), tmp_path / "sharded", shard=(2, 3)) is None  # others not done
    out = tmp_path / "sharded" / "tiny"
    assert not (out / MANIFEST).exists()
    assert json.loads((out / "progress-1of3.json").read_text())["done"] == n // 3 + 16
    resumed = TinyBackbone()
    assert run(s, resumed, tmp_path / "sharded", shard=(1, 3)) is None
    assert resumed.calls == int(np.ceil((2 * n // 3 - n // 3 - 16) / 16))  # only what was left
    with pytest.raises(DataError, match="being embedded in 3 shards"):
        run(s, TinyBackbone(), tmp_path / "sharded", shard=(0, 2))
    last = run(s, TinyBackbone(), tmp_path / "sharded", shard=(0, 3))
    np.testing.assert_array_equal(last.array, whole.array)
    assert sorted(p.name for p in out.iterdir()) == [
        "embeddings.npy",
        "frames.parquet",
        "manifest.json",
    ]
    again = TinyBackbone()
    assert run(s, again, tmp_path / "sharded", shard=(2, 3)).manifest == last.manifest
    assert again.calls == 0  # a finished store is current for every shard


@pytest.mark.parametrize(
    "flag, message",
    [
        (["--shard", "3/3"], "shard: expected i/n with 0 <= i < n"),
        (["--shard", "x"], "shard: expected i/n"),
        (["--device", "tpu"], "device: expected cpu, cuda, cuda:N or auto"),
        (["--precision", "fp8"], "precision: expected auto, 32, 16-mixed or bf16-mixed"),
    ],
)
def test_bad_shard_device_or_precision_exits_2(fake_root, flag, message, capsys):
    from lit_safety.cli import main

    root, _ = fake_root
    with pytest.raises(SystemExit) as e:
        main(["embed", "--data", str(root), "--backbone", "random-vit", *flag])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_a_cuda_device_on_a_machine_without_one_is_named(fake_root, capsys):
    from lit_safety.cli import main

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    root, _ = fake_root
    with pytest.raises(SystemExit) as e:
        main(["embed", "--data", str(root), "--backbone", "random-vit", "--device", "cuda"])
    assert (
        e.value.code == 2 and "torch.cuda.is_available() is False here" in capsys.readouterr().err
    )


def test_mixed_precision_is_part_of_the_store_key(fake_root, tmp_path):
    """bf16 autocast (the CPU's mixed precision; CUDA's default is 16-mixed) gives embeddings
    within bf16 rounding of full precision, is recorded, and a change of precision embeds again."""
    root, _ = fake_root
    s = read_scenarios(root)
    backbone = TinyBackbone()
    full = run(s, backbone, tmp_path).array.copy()
    assert (
        "precision" not in run(s, backbone, tmp_path).manifest
    )  # a full-precision store: as before
    calls = backbone.calls
    mixed = run(s, backbone, tmp_path, precision="bf16-mixed")
    assert backbone.calls > calls and mixed.manifest["precision"] == "bf16-mixed"
    np.testing.assert_allclose(mixed.array.astype(np.float32), full.astype(np.float32), atol=2e-2)
    calls = backbone.calls
    run(s, backbone, tmp_path, precision="bf16-mixed")
    assert backbone.calls == calls  # current: nothing embedded
    again = run(s, backbone, tmp_path, precision="32")
    assert backbone.calls > calls and "precision" not in again.manifest
    np.testing.assert_array_equal(again.array, full)
    with pytest.raises(ValueError, match="precision 'fp8'"):
        run(s, backbone, tmp_path, precision="fp8")


def test_backbones_embedded_together_decode_each_image_once(fake_root, tmp_path, monkeypatch):
    """One pass for two backbones of one preprocessing reads each image once and gives each the
    store it gets alone; a pass killed half-way resumes and loses nothing."""
    from lit_safety.data.scenarios import ScenarioSet

    root, _ = fake_root
    s = read_scenarios(root)
    alone = [run(s, TinyBackbone(name), tmp_path / "alone").array.copy() for name in ("t1", "t2")]
    reads = []
    load = ScenarioSet.load_image
    monkeypatch.setattr(
        ScenarioSet, "load_image", lambda self, *a, **k: reads.append(1) or load(self, *a, **k)
    )
    with pytest.raises(KeyboardInterrupt):  # t2 dies after its first batch; t1 has written it too
        run(s, [TinyBackbone("t1"), TinyBackbone("t2", fail_after=1)], tmp_path / "together")
    reads.clear()
    stores = run(s, [TinyBackbone("t1"), TinyBackbone("t2")], tmp_path / "together")
    images = len(s.frames) * len(s.cameras)
    assert len(reads) == images - 16 * len(s.cameras)  # the first batch of 16 frames was kept
    for store, want in zip(stores, alone, strict=True):
        np.testing.assert_array_equal(store.array, want)


def test_large_jpegs_decode_at_the_draft_scale(tmp_path):
    """A 1600x900 JPEG for a 224 backbone: request 398x224 (224/900 of it), and the decoder's
    1/4 DCT scale gives 400x225, the smallest at least that big."""
    from PIL import Image

    from lit_safety.backbones import Preprocess
    from lit_safety.data.scenarios import ScenarioSet

    p = Preprocess(224, (0.5,) * 3, (0.5,) * 3)
    assert p.draft_request((1600, 900)) == (398, 224)
    assert p.draft_request((400, 300)) is None  # under twice the target: a full decode
    path = tmp_path / "big.jpg"
    Image.new("RGB", (1600, 900), (200, 40, 10)).save(path)

    class One(ScenarioSet):
        def __init__(self):
            pass

        def image_path(self, row, camera):
            return path

    img = One().load_image(0, "Camera_Front", p.draft_request)
    assert img.size == (400, 225) and img.mode == "RGB"
    assert One().load_image(0, "Camera_Front").size == (1600, 900)
    assert p(img).shape == (3, 224, 224)


def test_a_subset_of_windows_keeps_the_chosen_segments_whole():
    import numpy as np
    import pandas as pd
    import torch

    from lit_safety.data.windows import SegmentWindows

    segments = pd.DataFrame(
        {"first": [0, 5, 10], "label": [0, 1, 2], "town": ["a", "b", "a"], "scenario": list("xyz")}
    )
    windows = SegmentWindows(
        {"e": torch.arange(15.0)[:, None, None]}, torch.zeros(15, 2), segments, 5
    )
    part = windows.subset(np.array([True, False, True]))
    assert len(part) == 2 and len(windows) == 3
    assert part.scenario_names.tolist() == ["x", "z"] and part.label.tolist() == [0, 2]
    batch = part[torch.arange(2)]
    assert batch["embeddings"]["e"][:, :, 0, 0].tolist() == [[0, 1, 2, 3, 4], [10, 11, 12, 13, 14]]
    assert batch["scenario"] == ["x", "z"]


def test_a_store_keeps_the_weights_that_made_it_for_the_filter(fake_root, tmp_path, monkeypatch):
    """ae-conv's weights live in one folder that every clone shares: another dataset's
    pre-training replaces them. The store keeps its own copy, and the filter's online embedder
    reads that copy, so it embeds as the store did."""
    from types import SimpleNamespace

    from lit_safety.backbones import create_backbone
    from lit_safety.backbones.autoencoder import default_path, pretrain
    from lit_safety.backbones.base import KEPT_WEIGHTS
    from lit_safety.filter.embedder import OnlineEmbedder

    monkeypatch.setenv("LIT_SAFETY_WEIGHTS", str(tmp_path / "shared"))  # this test's own
    root, _ = fake_root
    s = read_scenarios(root)
    images = torch.rand(8, 3, 64, 64) * 2 - 1
    pretrain(images, default_path(), latent=8, epochs=1, batch_size=8, seed=0, progress=False)
    made = create_backbone("ae-conv")
    store = run(s, made, root / "embeddings")  # where the filter looks for the dataset's stores
    assert (store.path / KEPT_WEIGHTS).exists()
    # another dataset's pre-training lands in the shared file
    pretrain(images, default_path(), latent=8, epochs=1, batch_size=8, seed=1, progress=False)
    assert create_backbone("ae-conv").weights_hash() != made.weights_hash()
    members = [SimpleNamespace(hparams=SimpleNamespace(backbone="ae-conv"))]
    online = OnlineEmbedder(members, root).backbones["ae-conv"]
    assert online.weights_hash() == made.weights_hash() == store.manifest["weights_hash"]
    with torch.no_grad():
        frame = online(online.preprocess(s.load_image(3, s.cameras[1]))[None])[0].numpy()
    np.testing.assert_allclose(store.array[3, 1], frame, atol=2e-3)  # float16 store
    # without the copy, the embedder refuses the replaced weights and says what to do
    (store.path / KEPT_WEIGHTS).unlink()
    with pytest.raises(DataError, match="pre-train ae-conv again"):
        OnlineEmbedder(members, root)
    # a current store made before stores kept them gets its copy from a rerun that embeds nothing
    run(s, made, root / "embeddings")
    assert OnlineEmbedder(members, root).backbones["ae-conv"].weights_hash() == made.weights_hash()
    # a copy that did not make the store is refused as well
    (store.path / KEPT_WEIGHTS).unlink()
    create_backbone("ae-conv").keep_weights(store.path)  # the replaced shared weights
    with pytest.raises(DataError, match="its copy does not match"):
        OnlineEmbedder(members, root)
