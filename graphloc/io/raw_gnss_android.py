"""Phone raw GNSS: Google Smartphone Decimeter Challenge files and Android GnssLogger ``Raw`` records.

Parsed by gnss-lib-py (``AndroidDerived2022`` for ``device_gnss.csv``, ``AndroidDerived2021`` for the
2021 ``*_derived.csv``, ``AndroidRawGnss`` for GnssLogger text), whose pseudorange construction and
measurement filters are the published ones (EUSPA white paper, Google's gps-measurement-tools):

* GSDC files carry satellite position, velocity and clock, iono, tropo and inter-signal bias per
  row (the challenge's own corrections) and the file's WLS baseline (``receiver_ecef``).
* GnssLogger ``Raw`` records carry no satellite states: they need broadcast or precise ephemeris,
  which gnss-lib-py would download. Nothing here goes to the network: given local RINEX navigation
  files (``nav=``) the GPS/Galileo/BeiDou/QZSS states come from them (``rawgnss.ephemeris``); the
  rest keep NaN states and the frontend counts each such satellite ``no_ephemeris``.

Clock: ``t`` is UTC POSIX seconds (the phone's ``utcTimeMillis``, or GPS time minus leap seconds).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Iterator

from ..core.rejections import LogReadError
from ..types import Stamped
from .raw_gnss_common import EphemerisSource, epochs_from_navdata
from .source import LogSource, register_source

__all__ = ["GsdcDeviceGnss", "GsdcDerived2021", "AndroidGnssLoggerRaw", "CODE_FILTERS"]

# gnss-lib-py's default filters minus the two carrier-phase ones (ADR valid / uncertainty): a code
# pseudorange is usable without a tracked carrier, and with them every record of pixel6.txt goes
CODE_FILTERS = {"bias_valid": True, "bias_uncertainty": 40.0, "arrival_time": True, "unknown_constellations": True,
                "time_valid": True, "state_decoded": True, "sv_time_uncertainty": 500.0}


def _header(path: Path, n: int = 4096) -> str:
    try:
        with open(path, encoding="utf8", errors="replace") as fh:
            return fh.read(n)
    except OSError as exc:
        raise LogReadError(path, f"cannot read: {exc}") from exc


def _parse(path: Path, parser, **kw):
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return parser(str(path), **kw)
    except (KeyError, ValueError, IndexError, TypeError) as exc:
        raise LogReadError(path, f"gnss_lib_py {parser.__name__} cannot parse it: {exc}") from exc


@register_source("gsdc_2022")
class GsdcDeviceGnss(LogSource):
    """GSDC 2022/2023 ``device_gnss.csv``: raw + derived rows, one epoch per ``utcTimeMillis``."""

    clock = "utc"

    @classmethod
    def can_open(cls, path: Path) -> bool:
        p = Path(path)
        return p.is_file() and p.suffix == ".csv" and "SvPositionXEcefMeters" in _header(p).split("\n", 1)[0]

    def _messages(self) -> Iterator[Stamped]:
        from gnss_lib_py.parsers.google_decimeter import AndroidDerived2022

        self.rejections = self._new_rejections()
        nav = _parse(self.path, AndroidDerived2022)
        unix = nav["unix_millis"].astype(float) / 1000.0
        yield from epochs_from_navdata(nav, self.path, self.rejections, unix_s=unix,
                                       range_rate="PseudorangeRateMetersPerSecond",
                                       range_rate_sigma="PseudorangeRateUncertaintyMetersPerSecond",
                                       discontinuity="HardwareClockDiscontinuityCount")


@register_source("gsdc_2021_derived")
class GsdcDerived2021(LogSource):
    """GSDC 2021 ``*_derived.csv``: satellite states and corrections per row, no Doppler, no baseline."""

    clock = "utc"

    @classmethod
    def can_open(cls, path: Path) -> bool:
        p = Path(path)
        return p.is_file() and p.suffix == ".csv" and "xSatPosM" in _header(p).split("\n", 1)[0]

    def _messages(self) -> Iterator[Stamped]:
        from gnss_lib_py.parsers.google_decimeter import AndroidDerived2021

        self.rejections = self._new_rejections()
        nav = _parse(self.path, AndroidDerived2021)
        yield from epochs_from_navdata(nav, self.path, self.rejections)


@register_source("android_raw")
class AndroidGnssLoggerRaw(EphemerisSource):
    """GnssLogger text ``Raw`` records; satellite states NaN (no ephemeris offline).

    gnss-lib-py's measurement filters (``CODE_FILTERS``) drop bad records; how many is counted as
    ``gnss_lib_py_measurement_filter`` (the rows before and after its filter step, in one parse).
    Old GnssLogger files without ``CodeType`` (v2, 2020) are refused by gnss-lib-py: a clear LogReadError.
    """

    @classmethod
    def can_open(cls, path: Path) -> bool:
        p = Path(path)
        return p.is_file() and p.suffix == ".txt" and "# Raw," in _header(p, 20000)

    def _messages(self) -> Iterator[Stamped]:
        from gnss_lib_py.parsers.android import AndroidRawGnss

        self.rejections = self._new_rejections()
        class Counted(AndroidRawGnss):
            n_unfiltered = 0

            def filter_raw_measurements(self, t_rx_secs):
                self.n_unfiltered = len(self)
                super().filter_raw_measurements(t_rx_secs)

        Counted.__name__ = AndroidRawGnss.__name__  # what a parse error names
        nav = _parse(self.path, Counted, filter_measurements=True, measurement_filters=CODE_FILTERS)
        self.rejections.add("gnss_lib_py_measurement_filter", self.path.name, nav.n_unfiltered - len(nav))
        unix = nav["unix_millis"].astype(float) / 1000.0
        for ep in epochs_from_navdata(nav, self.path, self.rejections, unix_s=unix,
                                      range_rate="PseudorangeRateMetersPerSecond",
                                      range_rate_sigma="PseudorangeRateUncertaintyMetersPerSecond",
                                      discontinuity="HardwareClockDiscontinuityCount"):
            yield ep if self.ephemeris is None else self.ephemeris.fill(ep)
