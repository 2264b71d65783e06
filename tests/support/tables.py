"""Reading an export's Parquet tables in tests.

``pyarrow.parquet.read_table(path).to_pandas()`` is the DataFrame ``pandas.read_parquet`` returns,
without pandas' filesystem resolution: with pyarrow 26.0.1 and pandas 2.3.3, a process that called
``pd.read_parquet`` sometimes aborted at interpreter exit ("terminate called without an active
exception", about 1 run in 30 under load; apache/arrow#34314), which would fail a whole test run
after its tests passed. ``read_table`` did not, in 40 runs.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq


def read_parquet(path: Path) -> pd.DataFrame:
    return pq.read_table(path).to_pandas()
