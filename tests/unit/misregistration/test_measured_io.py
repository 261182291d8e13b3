"""Measured interaction matrices on disk: HDF5, HDF5 telemetry, FITS; every error path."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from morfeo_calib.errors import MorfeoError
from morfeo_calib.misregistration import measured_io
from morfeo_calib.misregistration.measured_io import (
    FORMAT,
    read_measured,
    write_measured,
    write_measured_fits,
    write_telemetry,
)
from morfeo_calib.misregistration.measurement import BadMeasurement, MeasuredInteraction


def _measurements(rng):
    return [
        MeasuredInteraction("LGSWFS1", "M4", (2, 3, 7), rng.normal(size=(20, 3)), 30.0, 0.01),
        MeasuredInteraction("LGSWFS1", "DM2", (5, 9), rng.normal(size=(20, 2)), 30.0, None),
        MeasuredInteraction("LGSWFS2", "DM1", tuple(range(2, 40)), rng.normal(size=(16, 38)), 12.5),
    ]


def _same(a, b):
    assert a.pair == b.pair
    assert a.probe_modes == b.probe_modes
    assert a.zenith_angle_deg == b.zenith_angle_deg
    assert a.noise_rms == b.noise_rms
    np.testing.assert_array_equal(a.matrix, b.matrix)


def _by_pair(ms):
    return {m.pair: m for m in ms}


def test_hdf5_round_trip(tmp_path):
    ms = _measurements(np.random.default_rng(0))
    p = write_measured(tmp_path / "m.h5", ms)
    back = _by_pair(read_measured(p))
    assert set(back) == {m.pair for m in ms}
    for m in ms:
        _same(m, back[m.pair])
        assert back[m.pair].source == str(p)
    with h5py.File(p, "r") as fh:
        assert fh.attrs["format"] == FORMAT and fh.attrs["version"] == 1
        assert fh["LGSWFS1/M4/matrix"].attrs["units"] == "rad/m"
        assert fh["LGSWFS1/M4"].attrs["probe_modes"].dtype.kind == "i"
    assert [q.name for q in tmp_path.iterdir()] == ["m.h5"]  # no temporary left


def test_hdf5_write_is_atomic(tmp_path, monkeypatch):
    p = tmp_path / "m.h5"
    ms = _measurements(np.random.default_rng(1))
    write_measured(p, ms[:1])

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(measured_io.os, "replace", boom)
    with pytest.raises(RuntimeError):
        write_measured(p, ms)
    assert [q.name for q in tmp_path.iterdir()] == ["m.h5"]
    assert len(read_measured(p)) == 1  # the old file is intact


def test_fits_round_trip_and_transpose(tmp_path):
    from astropy.io import fits

    ms = _measurements(np.random.default_rng(2))
    p = write_measured_fits(tmp_path / "m.fits", ms)
    back = _by_pair(read_measured(p))
    for m in ms:
        _same(m, back[m.pair])
    with fits.open(p) as hdul:
        h = hdul[1]
        assert h.header["NAXIS1"] == 20 and h.header["NAXIS2"] == 3  # slopes, probes
        assert h.data.shape == (3, 20)
        assert h.header["PROBES"] == "2,3,7"


def test_fits_primary_hdu_pair(tmp_path):
    from astropy.io import fits

    a = np.arange(12.0).reshape(3, 4)  # (n_probes, n_slopes)
    hdu = fits.PrimaryHDU(a)
    hdu.header.update(WFS="LGSWFS3", DM="M4", PROBES="2, 4,6", ZENITH=10.0, NOISERMS=0.5)
    hdu.writeto(tmp_path / "p.fits")
    (m,) = read_measured(tmp_path / "p.fits")
    assert m.pair == ("LGSWFS3", "M4") and m.probe_modes == (2, 4, 6)
    assert m.noise_rms == 0.5 and m.zenith_angle_deg == 10.0
    np.testing.assert_array_equal(m.matrix, a.T)


def test_telemetry_is_demodulated(tmp_path):
    rng = np.random.default_rng(3)
    fs, n = 500.0, 4000
    freqs = np.array([11.0, 17.3, 23.9])
    t = np.arange(n) / fs
    d = rng.normal(size=(30, 3))
    cmd = 2e-8 * np.sin(2 * np.pi * np.outer(t, freqs))
    slopes = cmd @ d.T + rng.normal(0, 1e-8, (n, 30))
    p = tmp_path / "t.h5"
    write_telemetry(
        p, "LGSWFS4", "DM2", slopes=slopes, commands=cmd, frame_rate_hz=fs,
        frequencies_hz=freqs, probe_modes=[5, 6, 7], zenith_angle_deg=0.0,
    )  # fmt: skip
    (m,) = read_measured(p)
    assert m.pair == ("LGSWFS4", "DM2") and m.probe_modes == (5, 6, 7)
    noise = m.noise_per_probe()  # one value per demodulated column
    assert noise.shape == (3,) and np.all(noise > 0)
    assert np.all(np.max(np.abs(m.matrix - d), axis=0) < 5 * noise)
    # telemetry errors name the pair
    with h5py.File(p, "a") as fh:
        fh["LGSWFS4/DM2"].attrs["frequencies_hz"] = [11.0, 11.2, 23.9]
    with pytest.raises(BadMeasurement, match=r"t\.h5: pair LGSWFS4/DM2: telemetry: .*closer"):
        read_measured(p)
    with h5py.File(p, "a") as fh:
        del fh["LGSWFS4/DM2"].attrs["frame_rate_hz"]
    with pytest.raises(BadMeasurement, match="LGSWFS4/DM2: missing attribute 'frame_rate_hz'"):
        read_measured(p)
    with h5py.File(p, "a") as fh:
        del fh["LGSWFS4/DM2/commands"]
    with pytest.raises(BadMeasurement, match="LGSWFS4/DM2: missing dataset 'commands'"):
        read_measured(p)


def _good_h5(path, rng):
    write_measured(path, _measurements(rng)[:1])
    return path


def _mutations():
    def drop_root(fh):
        del fh.attrs["format"]

    def wrong_format(fh):
        fh.attrs["format"] = "something else"

    def new_version(fh):
        fh.attrs["version"] = 2

    def no_matrix(fh):
        del fh["LGSWFS1/M4/matrix"]

    def text_matrix(fh):
        del fh["LGSWFS1/M4/matrix"]
        fh["LGSWFS1/M4"].create_dataset("matrix", data=np.array([[b"a", b"b", b"c"]]))

    def one_d(fh):
        del fh["LGSWFS1/M4/matrix"]
        fh["LGSWFS1/M4/matrix"] = np.zeros(3)

    def bad_units(fh):
        fh["LGSWFS1/M4/matrix"].attrs["units"] = "arcsec/nm"

    def no_modes(fh):
        del fh["LGSWFS1/M4"].attrs["probe_modes"]

    def float_modes(fh):
        fh["LGSWFS1/M4"].attrs["probe_modes"] = [2.0, 3.0, 7.0]

    def zero_mode(fh):
        fh["LGSWFS1/M4"].attrs["probe_modes"] = [0, 3, 7]

    def few_modes(fh):
        fh["LGSWFS1/M4"].attrs["probe_modes"] = [2, 3]

    def no_zenith(fh):
        del fh["LGSWFS1/M4"].attrs["zenith_angle_deg"]

    def text_zenith(fh):
        fh["LGSWFS1/M4"].attrs["zenith_angle_deg"] = "thirty"

    def nan_noise(fh):
        fh["LGSWFS1/M4"].attrs["noise_rms"] = np.nan

    def dataset_not_group(fh):
        fh["LGSWFS9"] = np.zeros(2)

    def dm_not_group(fh):
        fh["LGSWFS1/DM9"] = np.zeros(2)

    def empty(fh):
        del fh["LGSWFS1"]

    return [
        (drop_root, "missing attribute 'format'"),
        (wrong_format, "attribute 'format' is 'something else'"),
        (new_version, "unsupported version 2"),
        (no_matrix, "pair LGSWFS1/M4: missing dataset 'matrix'"),
        (text_matrix, "pair LGSWFS1/M4: dataset 'matrix' has dtype"),
        (one_d, "pair LGSWFS1/M4: dataset 'matrix' has shape"),
        (bad_units, "pair LGSWFS1/M4: 'matrix' units 'arcsec/nm'"),
        (no_modes, "pair LGSWFS1/M4: missing attribute 'probe_modes'"),
        (float_modes, "pair LGSWFS1/M4: 'probe_modes' must be a non-empty 1-D integer"),
        (zero_mode, "pair LGSWFS1/M4: 'probe_modes' are 1-based"),
        (few_modes, "pair LGSWFS1/M4: 'matrix' has 3 columns for 2 probe_modes"),
        (no_zenith, "pair LGSWFS1/M4: missing attribute 'zenith_angle_deg'"),
        (text_zenith, "pair LGSWFS1/M4: attribute 'zenith_angle_deg' must be a number"),
        (nan_noise, "pair LGSWFS1/M4: attribute 'noise_rms' must be finite"),
        (dataset_not_group, "/LGSWFS9 is not a group"),
        (dm_not_group, "pair LGSWFS1/DM9: /LGSWFS1/DM9 is not a group"),
        (empty, "no /<wfs>/<dm> group"),
    ]


@pytest.mark.parametrize(
    ("mutate", "match"), _mutations(), ids=lambda x: getattr(x, "__name__", "")
)
def test_hdf5_errors_name_file_pair_and_field(tmp_path, mutate, match):
    p = _good_h5(tmp_path / "bad.h5", np.random.default_rng(4))
    with h5py.File(p, "a") as fh:
        mutate(fh)
    with pytest.raises(BadMeasurement, match="bad.h5") as info:
        read_measured(p)
    assert match in str(info.value)


def test_unknown_format_and_unreadable(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("slopes, commands\n")
    with pytest.raises(BadMeasurement, match=r"x\.txt: unknown format"):
        read_measured(p)
    with pytest.raises(BadMeasurement, match="cannot read"):
        read_measured(tmp_path / "missing.h5")
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(measured_io.HDF5_MAGIC + b"\0" * 8)
    with pytest.raises(BadMeasurement, match=r"trunc\.h5: cannot open as HDF5"):
        read_measured(trunc)


def _fits_cases():
    base = {"WFS": "LGSWFS1", "DM": "M4", "PROBES": "2,3", "ZENITH": 30.0}
    return [
        (
            {k: v for k, v in base.items() if k != "WFS"},
            np.zeros((2, 5)),
            "missing header keyword 'WFS'",
        ),
        ({k: v for k, v in base.items() if k != "PROBES"}, np.zeros((2, 5)), "keyword 'PROBES'"),
        ({k: v for k, v in base.items() if k != "ZENITH"}, np.zeros((2, 5)), "keyword 'ZENITH'"),
        ({**base, "PROBES": "2,x"}, np.zeros((2, 5)), "(pair LGSWFS1/M4): keyword 'PROBES' must"),
        ({**base, "ZENITH": "high"}, np.zeros((2, 5)), "(pair LGSWFS1/M4): attribute 'ZENITH'"),
        ({**base, "NOISERMS": "n/a"}, np.zeros((2, 5)), "'NOISERMS' must be a number"),
        (base, np.zeros((3, 5)), "image has 3 rows (NAXIS2) for 2 PROBES"),
        (base, np.zeros((2, 5, 2)), "image shape (2, 5, 2), expected 2-D"),
    ]


@pytest.mark.parametrize(("header", "data", "match"), _fits_cases())
def test_fits_errors(tmp_path, header, data, match):
    from astropy.io import fits

    hdu = fits.ImageHDU(data)
    hdu.header.update(header)
    fits.HDUList([fits.PrimaryHDU(), hdu]).writeto(tmp_path / "bad.fits")
    with pytest.raises(BadMeasurement, match="bad.fits: HDU 1") as info:
        read_measured(tmp_path / "bad.fits")
    assert match in str(info.value)


def test_fits_without_pairs(tmp_path):
    from astropy.io import fits

    fits.PrimaryHDU().writeto(tmp_path / "empty.fits")
    with pytest.raises(BadMeasurement, match="no image HDU"):
        read_measured(tmp_path / "empty.fits")


def test_missing_astropy_says_install_the_fits_extra(tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_astropy(name, *a, **k):
        if name.startswith("astropy"):
            raise ImportError("no astropy")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_astropy)
    ms = _measurements(np.random.default_rng(5))
    with pytest.raises(MorfeoError, match="'fits' extra"):
        write_measured_fits(tmp_path / "m.fits", ms)
    (tmp_path / "m.fits").write_bytes(b"SIMPLE  =                    T" + b" " * 50)
    with pytest.raises(MorfeoError, match="'fits' extra"):
        read_measured(tmp_path / "m.fits")


def test_write_refuses_bad_input(tmp_path):
    rng = np.random.default_rng(6)
    ms = _measurements(rng)
    with pytest.raises(BadMeasurement, match="nothing to write"):
        write_measured(tmp_path / "m.h5", [])
    with pytest.raises(BadMeasurement, match="pair written twice"):
        write_measured(tmp_path / "m.h5", [ms[0], ms[0]])
    bad = MeasuredInteraction("LGSWFS1", "M4", (2, 3), np.zeros((4, 3)), 0.0)
    with pytest.raises(BadMeasurement, match="LGSWFS1/M4: matrix shape"):
        write_measured_fits(tmp_path / "m.fits", [bad])
    bad = MeasuredInteraction("LGS/1", "M4", (2,), np.zeros((4, 1)), 0.0)
    with pytest.raises(BadMeasurement, match="without '/'"):
        write_measured(tmp_path / "m.h5", [bad])
    assert list(tmp_path.iterdir()) == []


def test_telemetry_writer_refuses_an_unusable_record(tmp_path):
    t = np.arange(1000) / 500.0
    cmd = np.sin(2 * np.pi * np.outer(t, [40.0, 41.0]))  # 1 Hz apart in 2 s: unresolved
    with pytest.raises(BadMeasurement, match="too short"):
        write_telemetry(
            tmp_path / "x.h5", "LGSWFS1", "M4", slopes=np.zeros((1000, 8)), commands=cmd,
            frame_rate_hz=500.0, frequencies_hz=[40.0, 41.0], probe_modes=[2, 3],
            zenith_angle_deg=30.0,
        )  # fmt: skip
    with pytest.raises(BadMeasurement, match="probe modes"):
        write_telemetry(
            tmp_path / "x.h5", "LGSWFS1", "M4", slopes=np.zeros((1000, 8)), commands=cmd,
            frame_rate_hz=500.0, frequencies_hz=[40.0, 61.0], probe_modes=[2],
            zenith_angle_deg=30.0,
        )  # fmt: skip
    assert not (tmp_path / "x.h5").exists()


def corrupt_doubles(path, dataset: str, n: int, seed: int = 0) -> None:
    """Overwrite ``n`` float64 values of ``dataset`` in the file's bytes (values up to
    1e289), as a bit-rotten disk or a faulty transfer would; attributes untouched."""
    with h5py.File(path, "r") as fh:
        ds = fh[dataset]
        offset, size = ds.id.get_offset(), ds.size
    rng = np.random.default_rng(seed)
    where = rng.choice(size, n, replace=False)
    values = 10.0 ** rng.uniform(-3, 289, n) * rng.choice([-1.0, 1.0], n)
    with open(path, "r+b") as fh:
        for k, v in zip(where, values, strict=True):
            fh.seek(offset + 8 * int(k))
            fh.write(np.float64(v).astype("<f8").tobytes())


def test_per_probe_noise_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    noise = np.array([0.01, 0.02, 0.05])
    m = MeasuredInteraction("LGSWFS1", "M4", (2, 3, 7), rng.normal(size=(20, 3)), 30.0, noise)
    back = read_measured(write_measured(tmp_path / "m.h5", [m]))[0]
    np.testing.assert_array_equal(back.noise_per_probe(), noise)
    back = read_measured(write_measured_fits(tmp_path / "m.fits", [m]))[0]
    np.testing.assert_array_equal(back.noise_per_probe(), noise)
    scalar = MeasuredInteraction("LGSWFS1", "M4", (2, 3, 7), m.matrix, 30.0, 0.02)
    back = read_measured(write_measured(tmp_path / "s.h5", [scalar]))[0]
    assert back.noise_rms == 0.02
    np.testing.assert_array_equal(back.noise_per_probe(), [0.02] * 3)
    with h5py.File(tmp_path / "s.h5", "r+") as fh:
        fh["LGSWFS1/M4"].attrs["noise_rms"] = np.array([0.1, 0.2])
    with pytest.raises(BadMeasurement, match=r"noise_rms.*one per probe \(3\)"):
        read_measured(tmp_path / "s.h5")


def test_corrupted_doubles_are_refused_by_the_checksum(tmp_path):
    rng = np.random.default_rng(4)
    m = MeasuredInteraction("LGSWFS1", "M4", tuple(range(2, 22)), rng.normal(size=(152, 20)), 30)
    p = write_measured(tmp_path / "m.h5", [m])
    corrupt_doubles(p, "LGSWFS1/M4/matrix", 40)
    with pytest.raises(BadMeasurement, match=r"pair LGSWFS1/M4: checksum mismatch: 'matrix'"):
        read_measured(p)
    # a file written without checksums (another writer) is read as it is
    with h5py.File(p, "r+") as fh:
        del fh["LGSWFS1/M4/matrix"].attrs["sha256"]
    assert np.max(np.abs(read_measured(p)[0].matrix)) > 1e100


def test_fits_checksum_and_telemetry_checksums(tmp_path):
    from astropy.io import fits

    rng = np.random.default_rng(5)
    m = MeasuredInteraction("LGSWFS1", "M4", (2, 3), rng.normal(size=(10, 2)), 30.0)
    p = write_measured_fits(tmp_path / "m.fits", [m])
    with fits.open(p, mode="update") as hdul:
        hdul[1].data[0, 3] = 1e200
    with pytest.raises(BadMeasurement, match="checksum mismatch: 'image'"):
        read_measured(p)
    t = np.arange(400) / 100.0
    cmd = np.sin(2 * np.pi * 11.0 * t)[:, None]
    slopes = cmd @ rng.normal(size=(1, 6))
    p = write_telemetry(
        tmp_path / "t.h5", "LGSWFS1", "M4", slopes=slopes, commands=cmd, frame_rate_hz=100.0,
        frequencies_hz=[11.0], probe_modes=[2], zenith_angle_deg=30.0,
    )  # fmt: skip
    read_measured(p)
    corrupt_doubles(p, "LGSWFS1/M4/slopes", 3)
    with pytest.raises(BadMeasurement, match="checksum mismatch: 'slopes'"):
        read_measured(p)


@pytest.mark.parametrize("keep", [0.5, 0.8, 0.95])
def test_a_file_truncated_after_its_header_names_the_file(tmp_path, keep):
    """Issue 30: an HDF5 file cut after the part h5py opens is refused with its name —
    exit 3 (integrity) when the cut is met while reading, exit 2 when it cannot open."""
    from morfeo_calib.errors import ProductIntegrityError

    p = _good_h5(tmp_path / "whole.h5", np.random.default_rng(5))
    data = p.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: int(keep * len(data))])
    with pytest.raises((BadMeasurement, ProductIntegrityError), match=r"cut\.h5") as info:
        read_measured(cut)
    assert isinstance(info.value, ProductIntegrityError) or "cannot open" in str(info.value)
