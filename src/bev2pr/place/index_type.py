"""Index types of a place database (``flat``, ``ivf<nlist>,flat``, ``ivf<nlist>,pq<m>``, ``hnsw<M>``) and the
faiss index each one makes (see :mod:`bev2pr.place.database`)."""
from __future__ import annotations

import re
from dataclasses import dataclass

import faiss

from bev2pr.place.errors import PlaceDatabaseError

INDEX_TYPES = "flat, ivf<nlist>,flat, ivf<nlist>,pq<m>, hnsw<M> (e.g. ivf1024,pq64, hnsw32)"


@dataclass(frozen=True)
class IndexType:
    """A parsed index type: ``kind`` is ``flat``, ``ivf_flat``, ``ivf_pq`` or ``hnsw``.

    Attributes:
        nlist: inverted lists (IVF kinds).
        m: PQ sub-quantizers (``ivf_pq``; must divide the descriptor size) or HNSW links per node (``hnsw``).
    """

    kind: str
    nlist: int | None = None
    m: int | None = None

    def __str__(self) -> str:
        return {"flat": "flat", "ivf_flat": f"ivf{self.nlist},flat", "ivf_pq": f"ivf{self.nlist},pq{self.m}",
                "hnsw": f"hnsw{self.m}"}[self.kind]

    @property
    def is_ivf(self) -> bool:
        """Whether the index has inverted lists (``nprobe`` applies)."""
        return self.kind in ("ivf_flat", "ivf_pq")


def parse_index_type(text: str, dim: int | None = None) -> IndexType:
    """``"flat"``, ``"ivf<nlist>,flat"``, ``"ivf<nlist>,pq<m>"`` or ``"hnsw<M>"`` (case and spaces ignored).

    Raises:
        PlaceDatabaseError: another string, a zero size, or (given ``dim``) a PQ ``m`` that does not divide it.
    """
    s = re.sub(r"\s+", "", str(text)).lower()
    want = f"valid index types: {INDEX_TYPES}"
    if s == "flat":
        return IndexType("flat")
    m = re.fullmatch(r"ivf(\d+),(flat|pq(\d+))", s)
    if m:
        nlist = int(m.group(1))
        if nlist < 1:
            raise PlaceDatabaseError(f"index type {text!r}: nlist must be ≥ 1; {want}")
        if m.group(2) == "flat":
            return IndexType("ivf_flat", nlist=nlist)
        pq = int(m.group(3))
        if pq < 1 or (dim is not None and dim % pq):
            divisors = [d for d in (8, 16, 32, 40, 64, 80, 128, 160) if dim and dim % d == 0]
            raise PlaceDatabaseError(f"index type {text!r}: pq<m> needs m ≥ 1 dividing the descriptor size "
                                     f"{dim}" + (f" (e.g. {', '.join(map(str, divisors))})" if divisors else ""))
        return IndexType("ivf_pq", nlist=nlist, m=pq)
    m = re.fullmatch(r"hnsw(\d+)", s)
    if m and int(m.group(1)) >= 2:
        return IndexType("hnsw", m=int(m.group(1)))
    raise PlaceDatabaseError(f"unknown index type {text!r}; {want}")


def new_faiss_index(kind: IndexType, dim: int, ef_construction: int):
    """An empty faiss index of ``kind`` for ``dim``-d descriptors (none for ``flat``, which searches the
    descriptors themselves)."""
    if kind.kind == "hnsw":
        index = faiss.IndexHNSWFlat(dim, kind.m)
        index.hnsw.efConstruction = int(ef_construction)
        return index
    quantizer = faiss.IndexFlatL2(dim)
    if kind.kind == "ivf_flat":
        return faiss.IndexIVFFlat(quantizer, dim, kind.nlist)
    return faiss.IndexIVFPQ(quantizer, dim, kind.nlist, kind.m, 8)
