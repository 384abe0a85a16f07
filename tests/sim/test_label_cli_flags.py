"""CLI wiring of `egophi-sim label --shard/--ray` (the sharded paths are tested in test_shard)."""

from egophi.sim.cli import main


def test_shard_needs_mjx(tmp_path, capsys):
    seq = tmp_path / "s.npz"
    seq.write_bytes(b"not read before the option check")
    rc = main(["label", "--sequence", str(seq), "--out", str(tmp_path / "o"),
               "--backend", "reference", "--shard", "auto"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--shard needs --backend mjx" in err[0]
    assert not (tmp_path / "o").exists()


def test_label_help_lists_multi_device_flags(capsys):
    try:
        main(["label", "--help"])
    except SystemExit as e:
        assert e.code == 0
    out = capsys.readouterr().out
    for flag in ("--shard", "--ray", "--ray-workers", "--ray-gpus"):
        assert flag in out
