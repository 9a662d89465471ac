"""Training records of a wavefront pass: what the bounce reports per vertex, and how it becomes Records.

A training pass runs the tracer's bounce in a Python loop. Per bounce, the bounce body fills a dict of
full-width per-lane outputs (``emitted``, ``nee``, the vertex's position, direction, pdf, ... and the
optional fields the guide asked for, added by :meth:`RecordBuilder.add_vertex_fields`);
:meth:`RecordBuilder.compress` keeps that bounce's contributions and gathers its records; once the
path loop ends, :meth:`RecordBuilder.finish` turns the per-bounce contributions into each record's
incident radiance Li and concatenates the bounces into one :class:`methods.base.Records`.
"""
from __future__ import annotations

from harness.render import backend
from methods.base import BASIC_RECORD_FIELDS, NEE_SAMPLE_FIELDS, NEXT_VERTEX_FIELDS, RECORD_FIELDS, Records

mi = backend.init()
import drjit as dr  # noqa: E402  (after the variant is set)


def _finite(x):
    return dr.all(dr.isfinite(x))


def bsdf_roughness(bsdf, si, active):
    """Per-lane roughness on the microfacet alpha scale, the ``roughness`` of queries and records.

    A lane whose BSDF has a glossy lobe gets its alpha: the "alpha" attribute of the rough plugins
    (roughconductor, roughplastic, roughdielectric, ...), the square of ``principled``'s "roughness"
    (Mitsuba's principled alpha is roughness², so a guide's sqrt gives back the roughness itself), or
    sqrt(alpha_u·alpha_v) for anisotropic microfacets. A lane with a diffuse lobe and no glossy one
    (diffuse, smooth plastic's base) gets 1, the roughest value; delta-only lanes, inactive lanes and
    glossy BSDFs that expose none of these attributes (blendbsdf, for one) get 0. Flags and attributes
    are read per lane, so a wavefront of mixed BSDFs needs no host-side loop.

    Defined here, beside the other vertex fields, because a guide's queries and its training records
    must describe a vertex the same way; the tracer uses it for both."""
    flags = bsdf.flags()
    glossy = active & mi.has_flag(flags, mi.BSDFFlags.Glossy)
    diffuse = active & mi.has_flag(flags, mi.BSDFFlags.Diffuse)
    alpha = bsdf.eval_attribute_1("alpha", si, glossy)
    # An absent attribute reads as 0, so each fallback is looked up only where the previous found none.
    missing = glossy & (alpha == 0.0)
    alpha = dr.select(missing, dr.square(bsdf.eval_attribute_1("roughness", si, missing)), alpha)
    missing = glossy & (alpha == 0.0)
    anisotropic = dr.sqrt(bsdf.eval_attribute_1("alpha_u", si, missing) * bsdf.eval_attribute_1("alpha_v", si, missing))
    alpha = dr.select(missing, anisotropic, alpha)
    return dr.select(glossy, alpha, dr.select(diffuse, mi.Float(1.0), mi.Float(0.0)))


class RecordBuilder:
    """Assembles the training records of one pass.

    ``target`` is the tracer's ``record_target`` (what a record's Li holds of the next vertex's
    emission: ``weighted`` | ``full`` | ``indirect``); ``fields`` the guide's ``record_fields`` (a
    guide that declares none gets the basic ones). Built per pass, so it sees the fields in force."""

    def __init__(self, target: str, fields):
        self.target = target
        self.wanted = set(fields) or set(BASIC_RECORD_FIELDS)

    # ---- inside the bounce (traced, full width) ---------------------------------------------------------
    def add_vertex_fields(self, out, si, bsdf, beta, nee_L, query, pdfs, nee_sample=None):
        """The optional record fields the guide asked for (Records), added to the bounce's outputs.

        ``query``: lanes whose vertex is described (smooth BSDF, valid hit); ``pdfs``: (BSDF pdf, guide
        pdf) of the sampled direction; ``nee_sample``: (direction, light pdf, MIS-weighted radiance,
        f·cos) of the light sample taken at the vertex, or None in a pass without NEE."""
        wanted = self.wanted
        if wanted & NEE_SAMPLE_FIELDS:
            if nee_sample is None:  # no NEE in this pass
                zero = dr.zeros(mi.Float, dr.width(si.p))
                out["nee_wo"], out["nee_pdf"] = dr.zeros(mi.Vector3f, dr.width(si.p)), zero
                out["nee_Li"], out["nee_bsdf_cos"] = mi.Spectrum(zero), mi.Spectrum(zero)
            else:
                d, pdf, Li, fcos = nee_sample
                ok = (pdf > 0) & _finite(Li) & _finite(fcos) & dr.isfinite(pdf)
                out["nee_wo"], out["nee_pdf"] = d, dr.select(ok, pdf, 0.0)
                out["nee_Li"], out["nee_bsdf_cos"] = dr.select(ok, Li, 0.0), dr.select(ok, fcos, 0.0)
        if "pdf_bsdf" in wanted or "pdf_guide" in wanted:
            out["pdf_bsdf"], out["pdf_guide"] = pdfs
        if "Ls_nee" in wanted:
            out["Ls_nee"] = dr.select(beta > 0, nee_L / beta, 0.0)
        need_next = bool(wanted & NEXT_VERTEX_FIELDS)
        if need_next:
            out["query"] = query
        if need_next or "roughness" in wanted:
            out["roughness"] = bsdf_roughness(bsdf, si, query)
        if need_next or "albedo_diffuse" in wanted or "albedo_specular" in wanted:
            out["albedo_diffuse"] = mi.Spectrum(bsdf.eval_diffuse_reflectance(si, query))
            out["albedo_specular"] = mi.Spectrum(bsdf.eval_attribute("specular_reflectance", si, query))

    # ---- after each bounce (evaluated) --------------------------------------------------------------------
    def compress(self, out):
        """Keep this bounce's per-lane contributions (full width) and its records (compacted).

        Only the asked-for vertex fields are gathered; pdf and beta_next are always needed (Li, checks).
        With ``next_*`` fields the vertex properties stay at full width, for the previous bounce's
        records to gather by lane."""
        idx = dr.compress(out["record"])
        fields = {"lane": idx}
        wanted = self.wanted
        own = wanted & (RECORD_FIELDS - NEXT_VERTEX_FIELDS - {"Li", "bounce", "sample_index", "beta"})
        for name in sorted(own | {"pdf", "beta_next"}):
            x = out[name]
            fields[name] = dr.gather(type(x), x, idx)
        keep = ("emitted", "emitted_raw", "nee")
        if wanted & NEXT_VERTEX_FIELDS:
            keep += ("query", "p", "n", "roughness", "albedo_diffuse", "albedo_specular")
        contrib = {k: out[k] for k in keep}
        dr.eval(fields, contrib)
        return contrib, fields

    # ---- once the path loop ended -------------------------------------------------------------------------
    def finish(self, bounces) -> Records:
        """Li at a record of bounce k = (contributions registered after it) / throughput after it.

        acc_k = E'_{k+1} + NEE_{k+1} + sum_{j >= k+2} (E_j + NEE_j), where E'_{k+1} is the emission at
        the next vertex as ``record_target`` says: MIS-weighted as rendered, unweighted, or none.
        NEE done at the record's own vertex belongs to its outgoing radiance and is never included.
        Suffix sums are built back to front, so nothing is subtracted (no cancellation).
        """
        target = self.target
        wanted = self.wanted
        n_bounces = len(bounces)
        zero = mi.Spectrum(0.0)
        suffix = [zero] * (n_bounces + 2)  # suffix[j] = sum_{i >= j} (E_i + NEE_i)
        for j in range(n_bounces - 1, -1, -1):
            contrib, _ = bounces[j]
            suffix[j] = suffix[j + 1] + contrib["emitted"] + contrib["nee"]
            dr.eval(suffix[j])
        parts = {name: [] for name in (wanted | {"Li"}) & RECORD_FIELDS}
        counts = {"candidates": 0, "dropped_nonfinite": 0, "dropped_zero_pdf": 0}
        for k in range(n_bounces):
            _, f = bounces[k]
            if dr.width(f["lane"]) == 0:
                continue
            if k + 1 < n_bounces:
                nxt, _ = bounces[k + 1]
                first = {"weighted": nxt["emitted"], "full": nxt["emitted_raw"], "indirect": zero}[target]
                acc = first + nxt["nee"] + suffix[k + 2]
            else:
                acc = zero
            acc = dr.gather(mi.Spectrum, acc, f["lane"]) if dr.width(acc) > 1 else mi.Spectrum(acc)
            beta = f["beta_next"]
            Li = dr.select(beta > 0, acc / beta, 0.0)
            extra = {"beta": beta}
            if wanted & NEXT_VERTEX_FIELDS:
                extra.update(self._next_vertex(bounces[k + 1][0] if k + 1 < n_bounces else None, f["lane"],
                                               target, beta))
            keep = _finite(Li) & dr.isfinite(f["pdf"]) & (f["pdf"] > 0)
            counts["candidates"] += dr.width(f["lane"])
            counts["dropped_nonfinite"] += int(dr.count(~_finite(Li) | ~dr.isfinite(f["pdf"]))[0])
            counts["dropped_zero_pdf"] += int(dr.count(dr.isfinite(f["pdf"]) & (f["pdf"] <= 0))[0])
            sel = dr.compress(keep)
            values = {"Li": Li, "bounce": dr.full(mi.UInt32, k, dr.width(f["lane"])), "sample_index": f["lane"],
                      **extra, **{name: f[name] for name in wanted & f.keys()}}
            for name in parts:
                x = values[name]
                parts[name].append(dr.gather(type(x), x, sel))
        rec = Records(counts=counts)
        size = 0
        for name, chunks in parts.items():
            if not chunks:
                continue
            merged = chunks[0] if len(chunks) == 1 else _concat(chunks)
            dr.eval(merged)
            rec.set(name, merged)
            size = dr.width(merged)
        rec.size = size
        counts["kept"] = size
        return rec

    @staticmethod
    def _next_vertex(nxt, lane, target, beta) -> dict:
        """``next_*`` record fields: the vertex each record's ray reached, gathered by lane."""
        m = dr.width(lane)
        if nxt is None:  # the path loop ended with this bounce: no next vertex was traced
            zero3 = dr.zeros(mi.Vector3f, m)
            return {"next_query": dr.zeros(mi.Bool, m), "next_p": zero3, "next_n": zero3,
                    "next_roughness": dr.zeros(mi.Float, m), "next_albedo_diffuse": dr.zeros(mi.Spectrum, m),
                    "next_albedo_specular": dr.zeros(mi.Spectrum, m), "next_Le": dr.zeros(mi.Spectrum, m)}
        take = lambda x: dr.gather(type(x), x, lane)  # noqa: E731
        first = {"weighted": nxt["emitted"], "full": nxt["emitted_raw"]}.get(target)
        Le = dr.zeros(mi.Spectrum, m) if first is None else take(first)
        return {"next_query": take(nxt["query"]), "next_p": mi.Vector3f(take(nxt["p"])), "next_n": take(nxt["n"]),
                "next_roughness": take(nxt["roughness"]), "next_albedo_diffuse": take(nxt["albedo_diffuse"]),
                "next_albedo_specular": take(nxt["albedo_specular"]),
                "next_Le": dr.select(beta > 0, Le / beta, 0.0)}


def _concat(chunks):
    """Concatenate Dr.Jit arrays of one type along the lane axis."""
    t = type(chunks[0])
    if dr.depth_v(t) > 1:
        return t(*[_concat([c[i] for c in chunks]) for i in range(len(chunks[0]))])
    out = dr.empty(t, sum(dr.width(c) for c in chunks))
    offset = 0
    for c in chunks:
        w = dr.width(c)
        # the offset is a kernel parameter, not a literal: a literal gives every record count its own
        # kernel, compiled inside a timed pass (26 compiles per short PPG cell, 5-12 ms each)
        dr.scatter(out, c, dr.arange(mi.UInt32, w) + dr.opaque(mi.UInt32, offset))
        offset += w
    return out


def merge_records(parts, first_lanes) -> Records:
    """The records of a pass traced in chunks, as one :class:`Records`: every field concatenated in
    chunk order, ``sample_index`` moved from the chunk's lanes to the pass's (``first_lanes``), the
    drop counts summed. The parts are consumed: their fields are released as they are merged."""
    parts = [(p, f) for p, f in zip(parts, first_lanes) if p is not None]
    for rec, first in parts:
        if first and rec.size and rec.sample_index is not None:
            rec.sample_index = rec.sample_index + dr.opaque(mi.UInt32, first)
    counts = {}
    for rec, _ in parts:
        for key, value in rec.counts.items():
            counts[key] = counts.get(key, 0) + value
    filled = [rec for rec, _ in parts if rec.size > 0]
    if len(filled) <= 1:  # nothing to concatenate
        out = filled[0] if filled else parts[0][0]
        out.counts = counts
        return out
    merged = Records(counts=counts)
    for name in RECORD_FIELDS:
        chunks = [rec.get(name) for rec in filled]
        if chunks[0] is not None:
            value = _concat(chunks)
            dr.eval(value)
            merged.set(name, value)
            # field by field, the chunks' copy goes as soon as it is merged (and back to the system,
            # not into Dr.Jit's cache, whose chunk-sized blocks the merged arrays cannot reuse): the
            # merge holds the records once plus one field, not twice (2.4 GB each at 1280x720)
            del chunks
            for rec in filled:
                rec.set(name, None)
            dr.flush_malloc_cache()
    merged.size = sum(rec.size for rec in filled)
    return merged
