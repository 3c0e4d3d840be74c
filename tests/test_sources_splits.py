import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from shapegen_data import splits
from shapegen_data.errors import InputError
from shapegen_data.sources import discover


def test_shapenet_records(shapenet):
    recs = discover(shapenet, "shapenet")
    assert len(recs) == 10
    by_cat = {r.category: r for r in recs}
    car = by_cat["02958343"]
    assert car.uid == "02958343_2cbe6850de4fa5a34a6a7ab072f22d7d"
    assert car.category_name == "car"
    assert car.rel_path == "02958343/2cbe6850de4fa5a34a6a7ab072f22d7d/models/model_normalized.obj"
    assert car.path.is_file()
    assert len({r.uid for r in recs}) == len(recs)


def test_shapenet_without_taxonomy_warns(shapenet, tmp_path: Path, caplog):
    dst = tmp_path / "sn"
    m = "03797390/f7fe99a57f62e816c4f5edb6ec6503e9"
    shutil.copytree(shapenet / m, dst / m)
    recs = discover(dst, "shapenet")
    assert recs[0].category_name == "03797390"
    assert "taxonomy.json" in caplog.text


def test_unreadable_taxonomy_names_file(shapenet, tmp_path: Path):
    dst = tmp_path / "sn"
    m = "03797390/f7fe99a57f62e816c4f5edb6ec6503e9"
    shutil.copytree(shapenet / m, dst / m)
    (dst / "taxonomy.json").write_text("{not json")
    with pytest.raises(InputError, match="taxonomy.json"):
        discover(dst, "shapenet")


def test_abc_and_folder_records(abc_root, broken_dir):
    abc = discover(abc_root, "abc")
    assert [r.model_id for r in abc] == ["00000003", "00000005", "00000655", "00004494"]
    assert all(r.uid.startswith("abc_") and r.category == "abc" for r in abc)
    folder = discover(broken_dir, "folder")
    assert len(folder) == 12
    sub = [r for r in folder if r.category == "missing_files_obj"]
    assert len(sub) == 2
    assert all("/" not in r.uid and "." not in r.uid for r in folder)


@pytest.mark.parametrize("source", ["shapenet", "abc", "folder"])
def test_bad_roots_name_path_and_layout(tmp_path: Path, source):
    with pytest.raises(InputError, match=str(tmp_path / "nope")):
        discover(tmp_path / "nope", source)
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty"):
        discover(tmp_path / "empty", source)


def test_wrong_layout_message(shapenet, abc_root):
    with pytest.raises(InputError, match="not a ShapeNetCore.v2 tree"):
        discover(abc_root, "shapenet")
    with pytest.raises(InputError, match="not an ABC tree"):
        discover(shapenet, "abc")


def test_uids_stable_across_copies_and_order(shapenet, tmp_path: Path):
    # Copy the tree in reverse order under another root: same uids, same records.
    dst = tmp_path / "copy"
    dirs = sorted(p for p in shapenet.rglob("*") if p.is_file())
    for p in reversed(dirs):
        q = dst / p.relative_to(shapenet)
        q.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(p, q)
    a = [(r.uid, r.rel_path) for r in discover(shapenet, "shapenet")]
    b = [(r.uid, r.rel_path) for r in discover(dst, "shapenet")]
    assert a == b


def _subset_of(split: dict) -> dict[str, str]:
    out = {}
    for s, cats in split.items():
        for cat, ids in cats.items():
            for i in ids:
                assert (cat, i) not in out, f"{cat}/{i} in two subsets"
                out[(cat, i)] = s
    return out


def test_shapenet_preset_every_model_once_unseen_in_test(shapenet):
    recs = discover(shapenet, "shapenet")
    sp = splits.make_split(recs, "shapenet-13-42")
    assigned = _subset_of(sp)
    assert set(assigned) == {(r.category, r.model_id) for r in recs}
    for (cat, _), s in assigned.items():
        if cat in splits.SHAPENET_UNSEEN_42:
            assert s == "test"
    assert set(splits.SHAPENET_SEEN_13).isdisjoint(splits.SHAPENET_UNSEEN_42)
    assert len(splits.SHAPENET_SEEN_13) == 13 and len(splits.SHAPENET_UNSEEN_42) == 42


def test_split_cli_same_file_for_copy_in_other_order(shapenet, tmp_path: Path):
    from click.testing import CliRunner
    from shapegen_data.cli import main

    dst = tmp_path / "copy"
    for p in sorted((p for p in shapenet.rglob("*") if p.is_file()), reverse=True):
        q = dst / p.relative_to(shapenet)
        q.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(p, q)
    r = CliRunner()
    a = r.invoke(main, ["split", str(shapenet), "--source", "shapenet", "--preset",
                        "shapenet-13-42", "--out", str(tmp_path / "a.json")])
    b = r.invoke(main, ["split", str(dst), "--source", "shapenet", "--preset",
                        "shapenet-13-42", "--out", str(tmp_path / "b.json")])
    assert a.exit_code == 0 and b.exit_code == 0, a.output + b.output
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    data = json.loads((tmp_path / "a.json").read_text())
    assert set(data) == {"train", "val", "test"}


def _fake_records(n_per_cat: dict[str, int], dataset="shapenet"):
    from shapegen_data.sources import Record
    out = []
    for cat, n in n_per_cat.items():
        for i in range(n):
            mid = f"m{cat}{i:05d}"
            out.append(Record(uid=f"{cat}_{mid}", dataset=dataset, category=cat, model_id=mid,
                              path=Path("/x"), rel_path="x"))
    return out


def test_seen_classes_split_per_synset_with_exact_fractions():
    recs = _fake_records({"02691156": 100, "03001627": 37, "03797390": 20})
    sp = splits.make_split(recs, "shapenet-13-42")
    assert len(sp["train"]["02691156"]) == 70
    assert len(sp["val"]["02691156"]) == 10
    assert len(sp["test"]["02691156"]) == 20
    assert sum(len(sp[s].get("03001627", [])) for s in splits.SUBSETS) == 37
    assert "03797390" not in sp["train"] and len(sp["test"]["03797390"]) == 20


def test_abc_preset_counts_and_order_independence():
    recs = _fake_records({"abc": 30_500}, dataset="abc")
    sp = splits.make_split(recs, "abc-30k")
    counts = {s: len(sp[s]["abc"]) for s in splits.SUBSETS}
    assert counts == {"train": 20_000, "val": 2_500, "test": 7_500}
    small = splits.make_split(recs[:120], "abc-30k")
    assert {s: len(small[s]["abc"]) for s in splits.SUBSETS} == {"train": 80, "val": 10,
                                                                   "test": 30}
    again = splits.make_split(list(reversed(recs[:120])), "abc-30k")
    assert again == small


def test_split_file_forms_and_missing_models(shapenet, tmp_path: Path, caplog):
    recs = discover(shapenet, "shapenet")
    car = next(r for r in recs if r.category == "02958343")
    p = tmp_path / "orig.json"
    p.write_text(json.dumps({"train": {"02958343": [car.model_id, "not_on_disk"]},
                             "test": [next(r for r in recs if r.category == "03797390").model_id]}))
    assigned = splits.assign(recs, splits.load_split(p), where=str(p))
    assert assigned[car.uid] == "train"
    assert list(assigned.values()).count("test") == 1
    assert "1 model(s) that are not on disk" in caplog.text
    sel = splits.select(recs, assigned, "train")
    assert [r.uid for r in sel] == [car.uid]
    (tmp_path / "bad.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="bad.json"):
        splits.load_split(tmp_path / "bad.json")
    with pytest.raises(InputError, match="missing.json"):
        splits.load_split(tmp_path / "missing.json")


# ----------------------------------------------------------------------------- split presets
def test_split_presets_are_data_files_in_splits_folder():
    from shapegen_data.config import load_split_preset, splits_dir
    repo = Path(__file__).resolve().parents[1]
    assert splits_dir().resolve() == repo / "splits"
    assert splits.PRESETS == ("abc-30k", "objaverse-counts", "shapenet-13-42")
    abc = load_split_preset("abc-30k")
    assert (abc.counts.train, abc.counts.val, abc.counts.test) == (20_000, 2_500, 7_500)


def test_one_copy_of_each_preset_and_the_package_links_to_it():
    """``splits/`` and ``blender_scenes/`` are the only copies; the package reaches them
    through links (shapegen_data/presets/{splits,scenes}), which the wheel resolves."""
    from shapegen_data.config import scenes_dir
    repo = Path(__file__).resolve().parents[1]
    assert scenes_dir().resolve() == repo / "blender_scenes"
    for link, target in (("splits", "splits"), ("scenes", "blender_scenes")):
        path = repo / "shapegen_data" / "presets" / link
        assert path.is_symlink() and path.resolve() == repo / target, path
    tops = [d for d in repo.iterdir() if d.is_dir() and not d.name.startswith(".")
            and d.name not in ("build", "shapegen_data")]  # the package only links
    names = [p.name for d in tops for p in d.rglob("*.toml")]
    assert len(names) == len(set(names)), sorted(names)  # no preset held twice
    assert not (repo / "blender_scenes" / "splits").exists()


def test_presets_are_read_when_asked_for_not_at_import():
    """Importing the package, its CLI and splits.py opens no preset; the first use does."""
    code = (
        "import sys\n"
        "opened = []\n"
        "sys.addaudithook(lambda e, a: opened.append(str(a[0])) if e == 'open' and "
        "str(a[0]).endswith('.toml') else None)\n"
        "import shapegen_data.cli, shapegen_data.splits, shapegen_data.pipeline\n"
        "assert opened == [], opened\n"
        "from shapegen_data import splits\n"
        "assert len(splits.SHAPENET_SEEN_13) == 13\n"
        "print(opened)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("shapenet-13-42.toml']"), r.stdout


def test_a_wheel_carries_both_presets_as_files(tmp_path):
    """The built wheel holds the linked presets as files (a link would not survive it)."""
    import zipfile
    repo = Path(__file__).resolve().parents[1]
    src = tmp_path / "src"  # a copy, so the build's build/ and egg-info stay out of the tree
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(repo / name, src / name)
    for name in ("splits", "blender_scenes"):
        shutil.copytree(repo / name, src / name)
    shutil.copytree(repo / "shapegen_data", src / "shapegen_data", symlinks=True,
                    ignore=shutil.ignore_patterns("__pycache__", "samples"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "-w", str(tmp_path),
                        "--no-deps", "--no-build-isolation", "--no-index", "-q"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    (whl,) = tmp_path.glob("shapegen-*.whl")
    with zipfile.ZipFile(whl) as z:
        got = {n: z.read(n) for n in z.namelist() if n.startswith("shapegen_data/presets/")}
        assert not [n for n in z.namelist() if n.endswith("synthetic.py")]  # a test double
    want = {f"shapegen_data/presets/{link}/{p.name}": p.read_bytes()
            for link, folder in (("splits", "splits"), ("scenes", "blender_scenes"))
            for p in (repo / folder).glob("*.toml")}
    assert got == want


def test_shapenet_preset_is_the_originals_class_lists(reference_dir):
    from shapegen_data.config import load_split_preset
    ref = json.loads((reference_dir / "shapenet_classes.json").read_text())
    sn = load_split_preset("shapenet-13-42")
    assert list(sn.seen) == ref["seen_13"] and list(sn.unseen) == ref["unseen_42"]


def test_a_copied_split_preset_defines_a_split(tmp_path):
    from shapegen_data.config import splits_dir
    from shapegen_data.sources import Record
    mine = tmp_path / "halves.toml"
    mine.write_text((splits_dir() / "abc-30k.toml").read_text()
                    .replace('name = "abc-30k"', 'name = "halves"')
                    .replace("counts = { train = 20000, val = 2500, test = 7500 }",
                             "counts = { train = 5, val = 0, test = 5 }"))
    recs = [Record(uid=f"abc_{i:04d}", dataset="abc", category="abc", model_id=f"{i:04d}",
                   path=tmp_path / f"{i}.obj", rel_path=f"{i}.obj", category_name="abc")
            for i in range(10)]
    s = splits.make_split(recs, mine)
    assert [len(s[k].get("abc", [])) for k in ("train", "val", "test")] == [5, 0, 5]
    assert splits.resolve_split(recs, "abc", str(mine)) == splits.assign(recs, s)


@pytest.mark.parametrize("body,key", [
    ('kind = "categories"\nseen = ["a"]\nfractions = { train = 0.5, val = 0.1, test = 0.1 }',
     "fractions"),
    ('kind = "categories"\nseen = ["a"]\nunseen = ["a"]', "unseen"),
    ('kind = "sideways"', "kind"),
    ('kind = "counts"\ncounts = { train = -1 }', "counts.train"),
    ('colour = "red"', "colour"),
])
def test_invalid_split_presets_name_file_and_key(tmp_path, body, key):
    from shapegen_data.config import load_split_preset
    from shapegen_data.errors import ConfigError
    p = tmp_path / "bad.toml"
    p.write_text(body + "\n")
    with pytest.raises(ConfigError) as e:
        load_split_preset(p)
    assert str(p) in str(e.value) and key in str(e.value)
