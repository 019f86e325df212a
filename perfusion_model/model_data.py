"""Load and validate the shipped Hagrot et al. 2019 model data (CC BY-NC-SA 4.0, see data/README.md).

A malformed file must fail at load with the file, row and column named: the simulator and the filter
both trust these numbers, so nothing downstream re-checks them.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DATA_DIR = Path(__file__).resolve().parent / "data"

METABOLITES = ("Ile", "Leu", "Met", "Phe", "Thr", "Trp", "Tyr", "Val", "Lys", "Ser", "Asn", "Pro",
               "NH4", "Lac", "Gly", "Cys", "Ala", "Glc", "Gln", "Glu", "Asp", "Biomass", "mAb")
N_METABOLITES = len(METABOLITES)      # 23
N_REACTIONS = 132
GLC = METABOLITES.index("Glc")        # 17 (0-based)
BIOMASS = METABOLITES.index("Biomass")
MAB = METABOLITES.index("mAb")
WMAX_SCALE = 10.81                    # mmol biomass per 1e9 cells: raw w_max is per cell


class ModelDataError(ValueError):
    """A model data file is missing, malformed or inconsistent; the message names file, row, column."""


@dataclass(frozen=True)
class ModelData:
    """The macro-reaction model: q = Amac @ w(c), w_l = wmax_l * prod_j h(c_j; Ka_lj, ki_lj)."""

    amac: np.ndarray        # (23, 132) stoichiometry
    wmax: np.ndarray        # (132,) per mmol biomass per day (raw / 10.81)
    ka: np.ndarray          # (132, 23) Monod saturation constants, mM (0 = no term)
    ki: np.ndarray          # (132, 23) inhibition coefficients 1/K_I, 1/mM (0 = none)
    base_medium: dict       # ILRO base medium, mM, by metabolite name


def _read_rows(path: Path) -> list[list[str]]:
    if not path.is_file():
        raise ModelDataError(f"{path}: file not found")
    with path.open(newline="") as fh:
        rows = [row for row in csv.reader(fh)]
    if not rows:
        raise ModelDataError(f"{path}: file is empty")
    return rows


def _number(path: Path, row: int, col: str, text: str, nonneg: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ModelDataError(f"{path}: row {row}, column {col!r}: not a number: {text!r}") from None
    if not math.isfinite(value):
        raise ModelDataError(f"{path}: row {row}, column {col!r}: not finite: {text!r}")
    if nonneg and value < 0:
        raise ModelDataError(f"{path}: row {row}, column {col!r}: must be >= 0, got {value}")
    return value


def _table(path: Path, first_header: str, row_names: list[str], columns: list[str],
           nonneg: bool) -> np.ndarray:
    """Read a named table, checking header, row labels, shape and every cell."""
    rows = _read_rows(path)
    header = rows[0]
    expected = [first_header] + columns
    if header != expected:
        for i, (got, want) in enumerate(zip(header + [""] * len(expected), expected)):
            if got != want:
                raise ModelDataError(f"{path}: header column {i + 1}: expected {want!r}, got {got!r}")
        raise ModelDataError(f"{path}: header has {len(header)} columns, expected {len(expected)}")
    body = rows[1:]
    if len(body) != len(row_names):
        raise ModelDataError(f"{path}: expected {len(row_names)} data rows, found {len(body)}")
    out = np.empty((len(row_names), len(columns)))
    for r, (row, name) in enumerate(zip(body, row_names), start=2):
        if len(row) != len(expected):
            raise ModelDataError(f"{path}: row {r}: expected {len(expected)} columns, found {len(row)}")
        if row[0] != name:
            raise ModelDataError(f"{path}: row {r}, column {first_header!r}: expected {name!r}, "
                                 f"got {row[0]!r}")
        for c, (col, text) in enumerate(zip(columns, row[1:])):
            out[r - 2, c] = _number(path, r, col, text, nonneg)
    return out


def load_model_data(data_dir: Path | str = DATA_DIR) -> ModelData:
    """Load Amac (23x132), the kinetic table (132 x (1 + 2*23)) and the base medium; validate all."""
    data_dir = Path(data_dir)
    reactions = [f"w{i}" for i in range(1, N_REACTIONS + 1)]

    met_path = data_dir / "metabolites.csv"
    met_rows = _read_rows(met_path)
    names = [row[1] if len(row) > 1 else "" for row in met_rows[1:]]
    if tuple(names) != METABOLITES:
        for i, (got, want) in enumerate(zip(names + [""] * N_METABOLITES, METABOLITES), start=2):
            if got != want:
                raise ModelDataError(f"{met_path}: row {i}, column 'metabolite': expected {want!r} "
                                     f"(model order), got {got!r}")
        raise ModelDataError(f"{met_path}: expected {N_METABOLITES} metabolites, found {len(names)}")
    base_medium = {row[1]: _number(met_path, i, "ILRO_base_medium_mM", row[2], nonneg=True)
                   for i, row in enumerate(met_rows[1:], start=2)}

    amac = _table(data_dir / "Amac_23x132.csv", "metabolite", list(METABOLITES), reactions,
                  nonneg=False)
    kin_cols = ["wmax_raw"] + [f"{p}_{m}" for m in METABOLITES for p in ("Ka", "ki")]
    kin = _table(data_dir / "theta_132x47_raw.csv", "macro", reactions, kin_cols, nonneg=True)
    ka, ki = kin[:, 1::2], kin[:, 2::2]
    if np.any(ka[:, [BIOMASS, MAB]] != 0) or np.any(ki[:, [BIOMASS, MAB]] != 0):
        raise ModelDataError(f"{data_dir / 'theta_132x47_raw.csv'}: Biomass and mAb must carry no "
                             "kinetic terms (they enter the kinetics as 0)")
    return ModelData(amac=amac, wmax=kin[:, 0] / WMAX_SCALE, ka=ka, ki=ki, base_medium=base_medium)


def load_validation_set(data_dir: Path | str = DATA_DIR) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 289 ILRO noise-free steady states: (medium, c_ss, q_ss), each (289, 23)."""
    data_dir = Path(data_dir)
    out = []
    for name in ("medium_mM", "c_ss_mM", "q_ss_per_mmolX_per_day"):
        path = data_dir / f"validation_ILRO_nominal_{name}.csv"
        rows = _read_rows(path)
        labels = [r[0] for r in rows[1:]]
        out.append(_table(path, "condition", labels, list(METABOLITES), nonneg=False))
    return tuple(out)
