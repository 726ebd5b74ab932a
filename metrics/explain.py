"""Scoring of generated explanations: action consistency and text overlap (BLEU-4, ROUGE-L, CIDEr-lite).

Consistency asks whether the action an explanation *states* (stop, slow, turn left/right,
accelerate, follow) matches what the executed controls *did* over the next seconds.
Overlap compares the text with reference explanations where a dataset has them. All
scores are computed here, without external packages.
"""

from __future__ import annotations

import math
import re
from collections import Counter

import numpy as np

MANEUVERS = ("stop", "slow", "turn_left", "turn_right", "accelerate", "follow")
HORIZON_S = 2.0
TURN_RAD = 0.2
"""Net heading change over the horizon that counts as a turn [rad] (about 11 degrees)."""
STOP_MPS = 0.5
SPEED_CHANGE_MPS = 1.0
SPEED_CHANGE_FRAC = 0.15
COMPATIBLE = {("follow", "accelerate"), ("accelerate", "follow"), ("slow", "stop")}
"""(stated, executed) pairs counted as consistent besides equality: speeding up while
'following', and saying 'slow' when the car in fact came to a stop."""

_TURN_WORDS = r"\b(turn|turns|turning|steer|steers|steering|curve|curves|bend|bends)\b"

_PATTERNS = (
    ("stop", r"\b(stop|stops|stopped|stopping|halt|halts|wait|waits|waiting|stay stopped|yield|yields)\b"),
    ("follow", r"\bchang(e|es|ing) (to the )?(left|right) lane\b|\bchang(e|es|ing) lanes\b"),
    ("turn_left", rf"{_TURN_WORDS}[^.]*?\bleft\b|\bleft turn\b"),
    ("turn_right", rf"{_TURN_WORDS}[^.]*?\bright\b|\bright turn\b"),
    ("slow", r"\b(slow|slows|slowing|slowed|slower|brake|brakes|braking|decelerate|decelerates|decelerating)\b"),
    ("accelerate", r"\b(accelerate|accelerates|accelerating|speeds? up|speeding up|faster|starts? moving|"
                   r"moving again)\b"),
    ("follow", r"\b(follow|follows|following|keep|keeps|keeping|continue|continues|continuing|maintain|maintains|"
               r"straight|cruise|cruises|proceed|proceeds|go|goes|drive|drives|driving)\b"),
)


def stated_maneuver(text: str | None) -> str | None:
    """The maneuver an explanation states, or None. Patterns are tried in order: stop, lane
    change (counted as follow: the heading barely changes), turns, slow, accelerate, follow."""
    if not text:
        return None
    t = text.lower()
    for name, pat in _PATTERNS:
        if re.search(pat, t):
            return name
    return None


def executed_maneuvers(speed_mps: np.ndarray, yaw_rad: np.ndarray, dt_s: float = 0.1,
                       horizon_s: float = HORIZON_S) -> np.ndarray:
    """What the vehicle did from each frame over the next ``horizon_s``: (N,) maneuver names.

    ``speed_mps``, ``yaw_rad``: (N,) executed speed and heading at ``dt_s``. Rules, in order:
    stop (speed at the horizon < 0.5 m/s), turn (|net heading change| >= 0.2 rad), slow /
    accelerate (speed change beyond max(1 m/s, 15 %)), else follow. The horizon is clipped
    at the end of the series.
    """
    v = np.asarray(speed_mps, np.float64)
    yaw = np.unwrap(np.asarray(yaw_rad, np.float64))
    n = len(v)
    k = max(1, int(round(horizon_s / dt_s)))
    end = np.minimum(np.arange(n) + k, n - 1)
    dv = v[end] - v
    dyaw = yaw[end] - yaw
    thr = np.maximum(SPEED_CHANGE_MPS, SPEED_CHANGE_FRAC * v)
    out = np.full(n, "follow", dtype=object)
    out[dv > thr] = "accelerate"
    out[dv < -thr] = "slow"
    out[dyaw <= -TURN_RAD] = "turn_right"
    out[dyaw >= TURN_RAD] = "turn_left"
    out[v[end] < STOP_MPS] = "stop"
    return out


def consistency(stated: list[str | None], executed: list[str]) -> dict:
    """Share of steps whose stated maneuver matches the executed one (None counts as a miss)."""
    n = len(stated)
    if n != len(executed):
        raise ValueError("stated and executed differ in length")
    ok = [s is not None and (s == e or (s, e) in COMPATIBLE) for s, e in zip(stated, executed)]
    parsed = sum(s is not None for s in stated)
    return {"consistency": float(np.mean(ok)) if n else float("nan"),
            "parsed_share": parsed / n if n else float("nan"), "n": n}


# --- text overlap --------------------------------------------------------------------------------


def _tokens(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", (text or "").lower())


def _ngrams(toks: list[str], n: int) -> Counter:
    return Counter(tuple(toks[i:i + n]) for i in range(len(toks) - n + 1))


def bleu4(hypotheses: list[str], references: list[list[str]]) -> float:
    """Corpus BLEU-4 (Papineni et al. 2002): clipped n-gram precisions, uniform weights,
    add-one smoothing for n > 1 (Lin & Och 2004), brevity penalty vs the closest reference length."""
    if len(hypotheses) != len(references):
        raise ValueError("hypotheses and references differ in length")
    match = [0] * 4
    total = [0] * 4
    hyp_len = ref_len = 0
    for h, refs in zip(hypotheses, references):
        ht = _tokens(h)
        rts = [_tokens(r) for r in refs] or [[]]
        hyp_len += len(ht)
        ref_len += min((abs(len(r) - len(ht)), len(r)) for r in rts)[1]
        for n in range(1, 5):
            hc = _ngrams(ht, n)
            maxref: Counter = Counter()
            for r in rts:
                maxref |= _ngrams(r, n)
            match[n - 1] += sum(min(c, maxref[g]) for g, c in hc.items())
            total[n - 1] += max(len(ht) - n + 1, 0)
    if hyp_len == 0:
        return 0.0
    logp = 0.0
    for n in range(4):
        m, t = (match[n], total[n]) if n == 0 else (match[n] + 1, total[n] + 1)
        if m == 0 or t == 0:
            return 0.0
        logp += 0.25 * math.log(m / t)
    bp = 1.0 if hyp_len > ref_len else math.exp(1 - ref_len / hyp_len)
    return float(bp * math.exp(logp))


def _lcs(a: list[str], b: list[str]) -> int:
    if not a or not b:
        return 0
    prev = [0] * (len(b) + 1)
    for x in a:
        cur = [0]
        for j, y in enumerate(b):
            cur.append(prev[j] + 1 if x == y else max(prev[j + 1], cur[j]))
        prev = cur
    return prev[-1]


def rouge_l(hypotheses: list[str], references: list[list[str]], beta: float = 1.2) -> float:
    """Mean sentence ROUGE-L F-score (Lin 2004), best over each sample's references."""
    scores = []
    for h, refs in zip(hypotheses, references):
        ht = _tokens(h)
        best = 0.0
        for r in refs:
            rt = _tokens(r)
            lcs = _lcs(ht, rt)
            if lcs == 0:
                continue
            p, rc = lcs / len(ht), lcs / len(rt)
            best = max(best, (1 + beta ** 2) * p * rc / (rc + beta ** 2 * p))
        scores.append(best)
    return float(np.mean(scores)) if scores else float("nan")


def cider_lite(hypotheses: list[str], references: list[list[str]]) -> float:
    """CIDEr-D-like score: mean over n = 1..4 of TF-IDF n-gram cosine similarity (IDF from the
    reference corpus), averaged over references, times 10. No length penalty or clipping."""
    docs = [[_tokens(r) for r in refs] for refs in references]
    n_docs = max(len(docs), 1)
    total = 0.0
    for n in range(1, 5):
        df: Counter = Counter()
        for refs in docs:
            df.update(set(g for r in refs for g in _ngrams(r, n)))

        def vec(toks, n=n, df=df):  # bound now: vec is called only in this iteration
            tf = _ngrams(toks, n)
            return {g: c * math.log(n_docs / max(df[g], 1.0)) for g, c in tf.items()}

        sims = []
        for h, refs in zip(hypotheses, docs):
            hv = vec(_tokens(h))
            s = 0.0
            for r in refs:
                rv = vec(r)
                num = sum(hv[g] * rv.get(g, 0.0) for g in hv)
                den = math.sqrt(sum(v * v for v in hv.values())) * math.sqrt(sum(v * v for v in rv.values()))
                s += num / den if den > 0 else 0.0
            sims.append(s / max(len(refs), 1))
        total += float(np.mean(sims)) if sims else 0.0
    return 10.0 * total / 4


def overlap_scores(hypotheses: list[str], references: list[list[str]]) -> dict:
    """BLEU-4, ROUGE-L and CIDEr-lite over the samples that have at least one reference."""
    keep = [i for i, r in enumerate(references) if r]
    h = [hypotheses[i] for i in keep]
    r = [references[i] for i in keep]
    if not keep:
        return {"bleu4": float("nan"), "rouge_l": float("nan"), "cider_lite": float("nan"), "n_with_reference": 0}
    return {"bleu4": bleu4(h, r), "rouge_l": rouge_l(h, r), "cider_lite": cider_lite(h, r),
            "n_with_reference": len(keep)}


AUTO_RATIONALE = {
    "stop": "the car stops and waits",
    "slow": "the car slows down",
    "turn_left": "the car turns left to follow the route",
    "turn_right": "the car turns right to follow the route",
    "accelerate": "the car speeds up because the road ahead is clear",
    "follow": "the car keeps following the lane",
}
"""Rationale used as training target where a frame has no reference explanation."""


def score_explanations(texts: list[str | None], query_frames: np.ndarray, speed_mps: np.ndarray,
                       yaw_rad: np.ndarray, dt_s: float = 0.1,
                       references: list[list[str]] | None = None) -> dict:
    """All explanation scores of one run.

    ``texts``: the explanation per query step; ``query_frames``: (Q,) index of each step into the
    executed series ``speed_mps`` / ``yaw_rad`` (N,) (the simulated speed and heading at ``dt_s``);
    ``references``: per step the reference explanations (empty list where none).
    """
    q = np.asarray(query_frames, dtype=int)
    if len(q) != len(texts):
        raise ValueError("texts and query_frames differ in length")
    done = executed_maneuvers(speed_mps, yaw_rad, dt_s)[q] if len(q) else np.array([], dtype=object)
    out = consistency([stated_maneuver(t) for t in texts], list(done))
    if references is not None:
        out.update(overlap_scores([t or "" for t in texts], references))
    return out
