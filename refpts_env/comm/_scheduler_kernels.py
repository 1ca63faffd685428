"""Compiled (numba) kernels of the channel's bookkeeping: one segment of the round robin
(:func:`refpts_env.comm.scheduler._serve`), and a burst's fragment arrival and hand-over
(:func:`refpts_env.comm.bursts._arrive`, :func:`~refpts_env.comm.bursts._collect`; both in one call: :func:`settle`).

Imported lazily through :func:`refpts_env.kernels.scheduler_kernels` (importing ``refpts_env`` does not load
numba); without numba the scheduler walks the rows in Python (the kernel's reference). :func:`walk` does
what one pass of ``_serve``'s outer loop does, in the same order and with the same IEEE operations (the
running sum of service times, each row's end ``start0 + run`` and start ``end - svc``, the lateness test
``end + latency - measured > max_age``; numba's default rounds each operation once and fuses no
multiply-add), so both give the same rows and the same floats, bit for bit
(``tests/test_channel_equivalence.py``). It only reads the queues' rows: discarding rows (which changes the
queues) stays in Python, so the walk stops at a row that must be discarded and resumes where it stopped.

State between the calls of one segment lives in the arrays the caller passes: ``ptr`` (each station's
next row in ``rows_of``), ``act`` and ``still`` (this round's stations and the next round's), ``ist``
(``[position in act, len(act), len(still), rows walked, row to discard]``) and ``fst`` (``[running sum,
start of the row that stopped the walk, start0, next offer]``).

:func:`walk_discarding` is :func:`walk` doing the common discards (slices of clean bursts) itself, logging
them for the caller; :func:`commit` does the bookkeeping of a walked segment (grouping by item, counters,
airtime summed by :func:`pairwise_sum` in numpy's own order, so the same float as ``ndarray.sum``).

:func:`arrive` and :func:`collect` do per (fragment, receiver) element what the numpy code does on the
whole (fragment x receiver) block: the same additions and comparisons, integer counts and byte sums
(exact in any order), and the channel's counter rows of the sender (:func:`arrive` also its distance-bin
counts). The latency draws stay in numpy (the same random stream), and so does any transcendental function
of them: :func:`arrive` computes only the uniform latency's ``latency_s + jitter_s * u``. :func:`frontier`
and :func:`largest_at_most` are ``bursts._decide``'s frontier scan and ``enforce_limit``'s tail bisection.
:func:`frontiers` and :func:`settle_pool` do ``_decide`` and :func:`settle` for every burst of a
``bursts.BurstPool`` (per-burst tables in, per-burst results out), burst after burst in the same order, with the
links of :func:`link_masks`;
:func:`gather` is ``scheduler._rows``' gathering over queues of pooled bursts, :func:`queue_kinds` the kinds of
their entries for ``scheduler._QueueTable``, and :func:`serve_pooled` the whole serve of such rows in one call
(:func:`walk`, the discards of ``scheduler._discard`` and :func:`commit`, writing into the pool);
:func:`prepare_serve` is :func:`prepare_pooled`, :func:`gather` and :func:`serve_pooled` in one call
(``scheduler._step_prepared``). With the radio on, :func:`settle_pool` also takes each burst's radio terms and draws
(``bursts._pool_radio``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: :func:`walk`'s results.
NO_ROWS, AFTER_T, DONE, STOPPED, DISCARD = 0, 1, 2, 3, 4


@njit(cache=True)
def _next_offer(alive, off, start0):  # pragma: no cover - compiled
    """The earliest offer time after ``start0`` among the live rows (inf if none)."""
    nxt = np.inf
    for i in range(off.size):
        if alive[i] and off[i] > start0 and off[i] < nxt:
            nxt = off[i]
    return nxt


@njit(cache=True)
def _setup(alive, off, st, busy, last, n_st, rows_of, lo, hi, ptr, act, ist, fst):  # pragma: no cover - compiled
    """Start a segment: the medium's start, the next offer, each ready station's rows in queue order and the
    stations in rotation order after ``last``; NO_ROWS, AFTER_T, or DONE (ready to walk).

    Offer times are finite (the channel checks its clock), so the smallest one found by ``<`` is the value
    numpy's ``min`` returns."""
    omin = np.inf
    any_alive = False
    for i in range(off.size):
        if alive[i]:
            if not any_alive or off[i] < omin:
                omin = off[i]
            any_alive = True
    if not any_alive:
        return NO_ROWS
    start0 = busy
    if omin > start0:  # Python's max(busy, omin): the first of equals
        start0 = omin
    fst[2] = start0
    fst[3] = _next_offer(alive, off, start0)
    # Ready rows per station (a stable counting sort: each station's rows keep their order).
    for s in range(n_st):
        hi[s] = 0
    for i in range(off.size):
        if alive[i] and off[i] <= start0:
            hi[st[i]] += 1
    pos = 0
    for s in range(n_st):
        lo[s] = pos
        pos += hi[s]
        hi[s] = lo[s]
    for i in range(off.size):
        if alive[i] and off[i] <= start0:
            s = st[i]
            rows_of[hi[s]] = i
            hi[s] += 1
    n_act = 0
    for d in range(n_st):  # rotation order after the last station served: (s - last - 1) mod n_st ascending
        s = (last + 1 + d) % n_st
        ptr[s] = lo[s]
        if hi[s] > lo[s]:
            act[n_act] = s
            n_act += 1
    ist[0] = 0
    ist[1] = n_act
    ist[2] = 0
    ist[3] = 0
    fst[0] = 0.0
    return DONE


@njit(cache=True)
def _has_row(s, rows_of, hi, ptr, alive):  # pragma: no cover - compiled
    """Skip station ``s``'s discarded rows; whether it has one left."""
    p = ptr[s]
    while p < hi[s] and not alive[rows_of[p]]:
        p += 1
    ptr[s] = p
    return p < hi[s]


@njit(cache=True)
def walk(
    init, alive, off, st, busy, last, n_st, t, svc, meas, lat, max_age,
    rows_of, lo, hi, ptr, act, still, out_r, out_s, out_e, ist, fst,
):  # fmt: skip  # pragma: no cover - compiled
    """One segment of the round robin (``init``: from its start; else resuming after a discard).

    Returns NO_ROWS (no live row), AFTER_T (the medium's start is after ``t``), DONE (every ready row
    walked), STOPPED (a row would start after ``t`` or at or after the next offer: its start in ``fst[1]``)
    or DISCARD (row ``ist[4]`` cannot arrive in time; the caller discards it, updates ``alive`` and resumes).
    The rows walked: ``out_r[:ist[3]]`` with their starts and ends.
    """
    if init:
        code = _setup(alive, off, st, busy, last, n_st, rows_of, lo, hi, ptr, act, ist, fst)
        if code != DONE:
            return code
        if fst[2] > t:
            return AFTER_T
    else:
        fst[3] = _next_offer(alive, off, fst[2])  # a discard may have removed the next offer
    start0, nxt = fst[2], fst[3]
    pos, n_act, n_still, m = ist[0], ist[1], ist[2], ist[3]
    total = fst[0]
    while n_act > 0:
        while pos < n_act:
            s = act[pos]
            if _has_row(s, rows_of, hi, ptr, alive):
                j = rows_of[ptr[s]]
                sv = svc[j]
                run = total + sv
                e = start0 + run
                b = e - sv
                if not (b <= t and b < nxt):
                    fst[1] = b
                    ist[0], ist[1], ist[2], ist[3] = pos, n_act, n_still, m
                    fst[0] = total
                    return STOPPED
                if e + lat - meas[j] > max_age:
                    ist[0], ist[1], ist[2], ist[3], ist[4] = pos, n_act, n_still, m, j
                    fst[0] = total
                    return DISCARD
                total = run
                out_r[m] = j
                out_s[m] = b
                out_e[m] = e
                m += 1
                ptr[s] += 1
            if _has_row(s, rows_of, hi, ptr, alive):
                still[n_still] = s
                n_still += 1
            pos += 1
        for i in range(n_still):
            act[i] = still[i]
        n_act = n_still
        n_still = 0
        pos = 0
    ist[0], ist[1], ist[2], ist[3] = pos, n_act, n_still, m
    fst[0] = total
    return DONE


#: :func:`arrive`'s latency modes: fixed ``lat``, ``lat + js * u`` from uniform draws ``u``, samples, or none (every
#: fragment surely in, in time: ``bursts._arrive``'s branch without draws).
LAT_FIXED, LAT_UNIFORM, LAT_SAMPLES, LAT_IN_TIME = 0, 1, 2, 3


@njit(cache=True, error_model="numpy")
def arrive(
    tx_end, f0, fidx, n, lat, js, draws, mode, lost, has_lost, sen, p_rad, u_rad, has_radio, measured_at, max_age,
    now, dst, bstate, pf, pd, pt, expired, loss, bins_row, tried, good,
):  # fmt: skip  # pragma: no cover - compiled
    """The outcome of ``n`` fragments at receivers ``dst``, as ``bursts._arrive`` computes it, and its
    ``Channel._count_bins`` (one call): each arrival ``te + latency``, late if ``arrival - measured_at >
    max_age``, dropped if late or lost, pending if it arrives after ``now``; the state written into ``bstate``,
    the pending ones (fragment, receiver, arrival) into ``pf``, ``pd``, ``pt`` in row-major order, the sender's
    counter rows ``expired`` (late, not lost) and ``loss`` (lost) added to per receiver.

    The ``n`` fragments are ``f0 + i`` (``fidx`` empty) or ``fidx[i]``, their airtime ends read from ``tx_end``.
    Each latency is ``lat`` (``mode`` LAT_FIXED), ``lat + js * draws[i]`` (LAT_UNIFORM: ``Channel._sample_latency``'s
    uniform arithmetic on its draws ``u``, the same two IEEE operations) or ``draws[i]`` (LAT_SAMPLES), row-major per
    fragment and receiver; with LAT_IN_TIME none is computed and every fragment not lost arrives. Fragment ``i``
    is lost at receiver ``r`` if the loss model's mask ``lost[i, r]`` says so (``has_lost``) or, with the radio
    (``has_radio``), if ``r`` cannot sense the sender (``sen[r]``) or its draw ``u_rad[i, r] < p_rad[r, 0]``: what
    ``bursts._arrive``'s numpy branch ORs into the mask. Per receiver ``dst[r]`` in a distance bin
    ``0 <= bins_row[dst[r]] < tried.size``, ``n`` attempts go to ``tried`` and the fragments neither late nor lost
    to ``good`` (integers, as ``_count_bins``). Returns (how many are pending, how many were dropped)."""
    r_n = dst.size
    drop_cnt = np.zeros(r_n, np.int64)
    lost_cnt = np.zeros(r_n, np.int64)
    contiguous = fidx.size == 0
    any_lost = has_lost or has_radio
    m = 0
    for f in range(n):
        row = f0 + f if contiguous else fidx[f]
        t_e = tx_end[row]
        for r in range(r_n):
            a = 0.0
            drop = False
            if mode == LAT_FIXED:
                a = t_e + lat
            elif mode == LAT_UNIFORM:
                a = t_e + (lat + js * draws[f * r_n + r])
            elif mode == LAT_SAMPLES:
                a = t_e + draws[f * r_n + r]
            if mode != LAT_IN_TIME:
                drop = a - measured_at > max_age
            if any_lost and ((has_lost and lost[f, r]) or (has_radio and (sen[r] or u_rad[f, r] < p_rad[r, 0]))):
                lost_cnt[r] += 1
                drop = True
            if drop:
                drop_cnt[r] += 1
                bstate[row, dst[r]] = 4  # DROPPED
            elif mode != LAT_IN_TIME and a > now:
                bstate[row, dst[r]] = 1  # PENDING
                pf[m] = row
                pd[m] = dst[r]
                pt[m] = a
                m += 1
            else:
                bstate[row, dst[r]] = 2  # ARRIVED
    dropped = 0
    nb = tried.size
    for r in range(r_n):
        d = dst[r]
        expired[d] += drop_cnt[r] - lost_cnt[r]  # late but not lost (lost_cnt is 0 without a loss mask)
        if any_lost:
            loss[d] += lost_cnt[r]
        dropped += drop_cnt[r]
        b = bins_row[d]
        if 0 <= b < nb:
            tried[b] += n
            good[b] += n - drop_cnt[r]
    return m, dropped


@njit(cache=True)
def collect(
    state, hi, sizes, present, counts, nbytes, ret, sel, deliv_p, deliv_b, newest, measured_at, pf, pd, pt, now,
):  # fmt: skip  # pragma: no cover - compiled
    """Hand over the ARRIVED fragments of ``state[:hi]`` (fragment x receiver), as ``bursts._collect`` does:
    per receiver the count and the bytes (``sizes``) of those fragments into ``counts`` and ``nbytes``, the
    fragments RETURNED (DROPPED at a receiver not ``present``), and ``ret`` (hi x receivers) whether each is
    RETURNED now; the receivers present that got one into ``sel`` (ascending), their counts and bytes added to
    the sender's rows ``deliv_p`` and ``deliv_b`` and ``measured_at`` raising their ``newest`` (what
    ``bursts._hand_over`` does per receiver). Nothing changes (and ``ret`` is not written) when no fragment
    arrived. First the pending arrivals (fragment ``pf``, receiver ``pd``, time ``pt``) due by ``now`` turn ARRIVED
    and the others move, in order, to the front of the three arrays. Returns (fragments handed over or dropped,
    receivers in ``sel``, pending arrivals left)."""
    n_pend = 0
    for i in range(pf.size):
        if pt[i] <= now:
            state[pf[i], pd[i]] = 2  # ARRIVED
        else:
            pf[n_pend] = pf[i]
            pd[n_pend] = pd[i]
            pt[n_pend] = pt[i]
            n_pend += 1
    n_rx = state.shape[1]
    total = 0
    for d in range(n_rx):
        c = 0
        nb = 0
        for f in range(hi):
            if state[f, d] == 2:  # ARRIVED
                c += 1
                nb += sizes[f]
        counts[d] = c
        nbytes[d] = nb
        total += c
    if total == 0:
        return 0, 0, n_pend
    n_sel = 0
    for d in range(n_rx):
        new = 3 if present[d] else 4  # RETURNED, or DROPPED: its receiver left before the packets reached it
        for f in range(hi):
            s = state[f, d]
            if s == 2:
                s = new
                state[f, d] = s
            ret[f, d] = s == 3
        if counts[d] and present[d]:
            sel[n_sel] = d
            n_sel += 1
            deliv_p[d] += counts[d]
            deliv_b[d] += nbytes[d]
            if measured_at > newest[d]:
                newest[d] = measured_at
    return total, n_sel, n_pend


@njit(cache=True, error_model="numpy")
def settle(
    tx_end, f0, fidx, n, lat, js, draws, mode, lost, has_lost, sen, p_rad, u_rad, has_radio, measured_at, max_age,
    now, dst, bstate, pf, pd, pt, n_pend, s, expired, loss, dist_bin, tried, good, n_open, hi, sizes, present,
    ret, work, deliv_p, deliv_b, newest,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`arrive` of ``n`` fragments (none if 0) of sender ``s``, then :func:`collect` of the burst, in one
    call: what ``bursts._arrive_compiled`` then ``bursts._collect`` do. The counter matrices are whole (row ``s``
    is the sender's); the burst's ``n_pend`` pending arrivals come first in ``pf``, ``pd``, ``pt``, the new ones
    follow them (their concatenation), and :func:`collect` runs when some pair is open (``n_open`` after the
    arrival) and ``hi > 0``, its counts, bytes and receivers in ``work`` (``[:A]``, ``[A:2A]``, ``[2A:]``).
    Returns (open pairs left, pending arrivals left, receivers handed to)."""
    if n:
        m, dropped = arrive(
            tx_end, f0, fidx, n, lat, js, draws, mode, lost, has_lost, sen, p_rad, u_rad, has_radio, measured_at,
            max_age, now, dst, bstate, pf[n_pend:], pd[n_pend:], pt[n_pend:], expired[s], loss[s], dist_bin[s],
            tried[s], good[s],
        )  # fmt: skip
        n_open += n * dst.size - dropped
        n_pend += m
    if hi == 0 or n_open == 0:
        return n_open, n_pend, 0
    a = bstate.shape[1]
    total, n_sel, n_pend = collect(
        bstate, hi, sizes, present, work[:a], work[a : 2 * a], ret, work[2 * a :], deliv_p[s], deliv_b[s],
        newest[s], measured_at, pf[:n_pend], pd[:n_pend], pt[:n_pend], now,
    )  # fmt: skip
    return n_open - total, n_pend, n_sel


@njit(cache=True, error_model="numpy")
def pairwise_sum(a, lo, n):  # pragma: no cover - compiled
    """``a[lo:lo + n].sum()`` as numpy sums a contiguous float64 array: plainly below 8 terms, with 8 accumulators
    up to 128, halves (at a multiple of 8) beyond; the same additions in the same order, so the same float."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    if n <= 128:
        r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
        r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
        i = 8
        while i < n - (n % 8):
            j = lo + i
            r0 += a[j]
            r1 += a[j + 1]
            r2 += a[j + 2]
            r3 += a[j + 3]
            r4 += a[j + 4]
            r5 += a[j + 5]
            r6 += a[j + 6]
            r7 += a[j + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < n:
            res += a[lo + i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return pairwise_sum(a, lo, n2) + pairwise_sum(a, lo + n2, n - n2)


@njit(cache=True, error_model="numpy")
def commit(
    m, out_r, out_s, out_e, item, frag, air, st_of, alive, gi, gb, gf, frag_p, start_p, end_p,
    sent_p, sent_b, airtime, last_end,
):  # fmt: skip  # pragma: no cover - compiled
    """The bookkeeping of ``scheduler._commit`` for the ``m`` rows :func:`walk` put on air (``out_r``, in schedule
    order, with their starts and ends): the rows grouped by item in item order, each group in schedule order
    (a stable counting sort; their fragments, starts and ends into ``frag_p``, ``start_p``, ``end_p``, group
    ``g`` of item ``gi[g]`` at ``[gb[g], gb[g + 1])``, its first and last fragment at ``gf[2 g]``, ``gf[2 g + 1]``),
    the rows no longer ``alive``, and per group its
    station's (``st_of[item]``) counters: rows and on-air bytes sent (integers), airtime (``(ends -
    starts).sum()`` in numpy's order) and the last end. Returns the number of groups; the items' own state
    (``tx_end``, cursor, packets) is the caller's."""
    n_items = gb.size - 1
    cnt = np.zeros(n_items + 1, np.int64)
    for i in range(m):
        cnt[item[out_r[i]] + 1] += 1
    for ii in range(n_items):
        cnt[ii + 1] += cnt[ii]
    pos = cnt[:n_items].copy()
    air_p, dur = np.empty(m), np.empty(m)
    for i in range(m):
        j = out_r[i]
        p = pos[item[j]]
        pos[item[j]] += 1
        frag_p[p] = frag[j]
        start_p[p] = out_s[i]
        end_p[p] = out_e[i]
        air_p[p] = air[j]
        dur[p] = out_e[i] - out_s[i]
        alive[j] = False
    ng = 0
    gb[0] = 0
    for ii in range(n_items):
        a, b = cnt[ii], cnt[ii + 1]
        if b == a:
            continue
        gi[ng] = ii
        gb[ng + 1] = b
        gf[2 * ng] = frag_p[a]
        gf[2 * ng + 1] = frag_p[b - 1]
        ng += 1
        s = st_of[ii]
        sent_p[s] += b - a
        sent_b[s] += np.int64(0.0 + pairwise_sum(air_p, a, b - a))  # integral floats: exact
        airtime[s] += 0.0 + pairwise_sum(dur, a, b - a)
        if end_p[b - 1] > last_end[s]:
            last_end[s] = end_p[b - 1]
    return ng


#: Flags of :func:`serve_pooled`'s result (SERVE_STUCK: a discard left its own row ``ist[4]`` waiting; the serve
#: stopped there instead of walking to that row again forever).
SERVE_RAN_OUT, SERVE_TOUCHED, SERVE_STUCK = 1, 2, 4


@njit(cache=True, error_model="numpy")
def _discard_pooled(
    j, alive, st, meas, air, item, frag, item_q, q_st, q_off, q_c, q_e, q_meas, discarded, tx_end, sizes, o, expired_tx,
):  # fmt: skip  # pragma: no cover - compiled
    """``scheduler._discard`` of row ``j`` and its ``_still_waiting`` over queues of pooled bursts (entry ``q``: station
    ``q_st[q]``, pool offset ``q_off[q]``, waiting in ``[q_c[q], q_e[q])``): from ``j``'s entry on, in its station's
    queue, every waiting fragment of an entry with ``j``'s measurement time at least as long as ``j`` (of ``j``'s own
    entry, from ``j``'s fragment on) is discarded, counted in ``expired_tx``, and the station's rows on them die."""
    s, mj, aj, f0 = st[j], meas[j], air[j], frag[j]
    q0 = item_q[item[j]]
    n = 0
    q = q0
    while q < q_st.size and q_st[q] == s:  # a station's entries are contiguous, in queue order
        if q_meas[q] == mj:
            b, c = q_off[q], q_c[q]
            if q == q0 and f0 > c:
                c = f0
            for f in range(c, q_e[q]):
                if not discarded[b + f] and sizes[b + f] + o >= aj:
                    discarded[b + f] = True
                    tx_end[b + f] = -np.inf
                    n += 1
        q += 1
    expired_tx[s] += n
    for i in range(alive.size):
        if alive[i] and st[i] == s and discarded[q_off[item_q[item[i]]] + frag[i]]:
            alive[i] = False


@njit(cache=True, error_model="numpy")
def serve_pooled(
    t, svc, meas, lat, max_age, st, off, air, item, frag, q_st, q_off, q_c, q_e, q_meas, q_item,
    discarded, tx_end, sizes, o, k, busy_until, last_served, n_st,
    alive, rows_of, lo, hi, ptr, act, still, out_r, out_s, out_e, ist, fst, gi, gb, gf, frag_p, start_p, end_p,
    sent_p, sent_b, airtime, last_end, expired_tx,
):  # fmt: skip  # pragma: no cover - compiled
    """``scheduler._serve_compiled`` of server ``k`` in one call when every queued item is a burst of the pool (the
    rows and queue entries of ``_scheduler_kernels.gather``): segments walked by :func:`walk`, each due discard done
    by :func:`_discard_pooled`, each walked segment committed by :func:`commit`, its ends written into the pool's
    ``tx_end`` and each burst's new cursor into ``q_c`` (the caller sets the bursts' cursors and trims the queues),
    the medium's ``busy_until[k]`` and ``last_served[k]`` moved on; the same order of operations as the Python
    loop. Returns SERVE_RAN_OUT if the rows ran out before ``t`` (the caller gathers more), plus SERVE_TOUCHED if
    a row was committed or discarded (the queues need the trim the Python loop does after each); SERVE_STUCK (with
    SERVE_TOUCHED) if a discard left its own row ``ist[4]`` (of station ``ist[5]``) waiting: the caller raises."""
    n_items = gb.size - 1
    item_q = np.empty(n_items, np.int64)  # each gathered item's queue entry
    for q in range(q_item.size):
        if q_item[q] >= 0:
            item_q[q_item[q]] = q
    st_of = np.empty(n_items, np.int64)
    for ii in range(n_items):
        st_of[ii] = q_st[item_q[ii]]
    alive[:] = True
    init = True
    touched = 0
    while True:
        code = walk(
            init, alive, off, st, busy_until[k], last_served[k], n_st, t, svc, meas, lat, max_age,
            rows_of, lo, hi, ptr, act, still, out_r, out_s, out_e, ist, fst,
        )  # fmt: skip
        if code == NO_ROWS:
            return SERVE_RAN_OUT | touched
        if code == AFTER_T:
            return touched
        m = ist[3]
        if code == DISCARD:
            touched = SERVE_TOUCHED
            _discard_pooled(
                ist[4], alive, st, meas, air, item, frag, item_q, q_st, q_off, q_c, q_e, q_meas, discarded, tx_end,
                sizes, o, expired_tx,
            )  # fmt: skip
            if alive[ist[4]]:  # the walk would come back to this row forever
                ist[5] = st[ist[4]]  # (its station, for the caller's error)
                return SERVE_STUCK | touched
            init = m == 0  # nothing walked yet: start over (the medium's start may move)
            continue
        if m == 0:
            return touched
        touched = SERVE_TOUCHED
        ng = commit(
            m, out_r, out_s, out_e, item, frag, air, st_of, alive, gi, gb, gf, frag_p, start_p, end_p,
            sent_p, sent_b, airtime, last_end,
        )  # fmt: skip
        for g in range(ng):  # scheduler._commit_items: each burst's ends and cursor
            q = item_q[gi[g]]
            b = q_off[q]
            for p in range(gb[g], gb[g + 1]):
                tx_end[b + frag_p[p]] = end_p[p]
            q_c[q] = gf[2 * g + 1] + 1
        busy_until[k] = out_e[m - 1]
        last_served[k] = st[out_r[m - 1]]
        if code == STOPPED and fst[1] > t:
            return touched
        init = True


#: Kinds of the queue entries :func:`walk_discarding` reads.
Q_OTHER, Q_CLEAN, Q_GONE = 0, 1, 2


@njit(cache=True)
def queue_kinds(q_off, q_c, q_e, discarded, kind):  # pragma: no cover - compiled
    """``scheduler._QueueTable``'s kinds of queue entries that are all pooled bursts (entry ``q`` at pool offset
    ``q_off[q]``, waiting in ``[q_c[q], q_e[q])``): Q_GONE if nothing waits or every waiting fragment is
    ``discarded``, Q_CLEAN if none is, else Q_OTHER."""
    for q in range(q_off.size):
        c, e, o = q_c[q], q_e[q], q_off[q]
        n_d = 0
        for f in range(c, e):
            if discarded[o + f]:
                n_d += 1
        kind[q] = Q_GONE if n_d == e - c or c >= e else Q_CLEAN if n_d == 0 else Q_OTHER


@njit(cache=True, error_model="numpy")
def walk_discarding(
    init, alive, off, st, busy, last, n_st, t, svc, meas, lat, max_age,
    rows_of, lo, hi, ptr, act, still, out_r, out_s, out_e, ist, fst,
    item, frag, air, q_item, q_meas, q_kind, q_min_air, q_c, q_e, q_lo, q_hi, log_q, log_a, expired_tx,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`walk`, doing the common discards itself instead of returning DISCARD for them.

    The queues of the walked stations are the entries ``q_lo[s]:q_hi[s]`` of station ``s`` in queue order:
    the gathered item ``q_item`` (-1 if none of its rows was gathered), its measurement time, its kind
    (Q_CLEAN: a burst none of whose waiting fragments ``[q_c, q_e)`` was discarded, Q_GONE: a burst with
    nothing waiting, Q_OTHER: anything else), and its smallest on-air size ``q_min_air``. ``scheduler._discard``
    of row ``j`` turns, for the entries from ``j``'s item on with its measurement time, into slices
    ``[max(c, f0) or c, e)`` when each of them is Q_GONE, or Q_CLEAN and at least as long as the row: then
    the slice goes into the log (``log_q``, ``log_a``; the caller writes the bursts' arrays), its rows die
    (what ``_still_waiting`` finds), ``expired_tx[s]`` counts them, and the walk resumes as ``_serve_compiled``
    resumes it. Otherwise DISCARD is returned as by :func:`walk` (so too if such a discard left ``j`` waiting, which
    consistent queues never do: the caller's discard then). The log's length goes into ``ist[5]``."""
    n_log = 0
    while True:
        code = walk(
            init, alive, off, st, busy, last, n_st, t, svc, meas, lat, max_age,
            rows_of, lo, hi, ptr, act, still, out_r, out_s, out_e, ist, fst,
        )  # fmt: skip
        if code != DISCARD:
            break
        j = ist[4]
        s = st[j]
        q0 = -1
        for q in range(q_lo[s], q_hi[s]):
            if q_item[q] == item[j]:
                q0 = q
                break
        if q0 < 0:
            break
        ok = True
        for q in range(q0, q_hi[s]):
            if q_meas[q] != meas[j] or q_kind[q] == Q_GONE:
                continue
            if q_kind[q] != Q_CLEAN or not q_min_air[q] >= air[j]:
                ok = False
                break
        if not ok:
            break
        f0 = frag[j]
        n = 0
        for q in range(q0, q_hi[s]):
            if q_meas[q] != meas[j] or q_kind[q] == Q_GONE:
                continue
            c, e = q_c[q], q_e[q]
            a = c
            if q == q0 and f0 > c:
                a = f0
            if a >= e:
                continue
            log_q[n_log] = q
            log_a[n_log] = a
            n_log += 1
            n += e - a
            q_kind[q] = Q_GONE if a == c else Q_OTHER
            ii = q_item[q]
            if ii >= 0:
                for i in range(alive.size):
                    if alive[i] and item[i] == ii and frag[i] >= a:
                        alive[i] = False
        expired_tx[s] += n
        if alive[j]:  # (not on consistent queues) the caller's discard of ``j`` then, not this walk's again
            break
        init = ist[3] == 0  # nothing walked yet: start over (the medium's start may move)
    ist[5] = n_log
    return code


@njit(cache=True, error_model="numpy")
def largest_at_most(cum, o, value, lo, hi):  # pragma: no cover - compiled
    """``scheduler._largest_at_most``: the largest ``x`` in ``[lo, hi - 1]`` with ``cum[x] + o x <= value`` (``lo``
    if none), by the same bisection (integers compared with the float ``value`` as numpy compares them)."""
    a, b = lo, hi - 1
    if cum[a] + o * a > value:
        return lo
    while a < b:
        m = (a + b + 1) // 2
        if cum[m] + o * m <= value:
            a = m
        else:
            b = m - 1
    return a


@njit(cache=True, error_model="numpy")
def frontier(tx_end, discarded, lo, hi, now, fidx):  # pragma: no cover - compiled
    """What ``bursts._decide`` finds in ``[lo, hi)``: ``k``, ``hi`` if the last airtime ended by ``now``,
    else the first fragment whose airtime did not (``argmin`` of ``tx_end <= now``), and the fragments of
    ``[lo, k)`` not discarded, ascending, into ``fidx``. Returns (k, their number)."""
    if tx_end[hi - 1] <= now:
        k = hi
    else:
        k = lo
        while tx_end[k] <= now:
            k += 1
    n = 0
    for f in range(lo, k):
        if not discarded[f]:
            fidx[n] = f
            n += 1
    return k, n


@njit(cache=True)
def link_masks(pos_known, dist, present, comm_range, in_all, oor_all):  # pragma: no cover - compiled
    """``bursts._Links.all_rows``' receivers in range and out of range of every sender, into ``in_all`` and
    ``oor_all`` (A, A): ``r`` present and not ``s``, in range where ``dist[s, r] <= comm_range`` (an unknown
    sender position counts as an infinite distance, a NaN one as out of range: numpy's comparisons)."""
    a = dist.shape[0]
    for s in range(a):
        for r in range(a):
            rx = present[r] and r != s
            d = dist[s, r] if pos_known[s] else np.inf
            inr = rx and d <= comm_range
            in_all[s, r] = inr
            oor_all[s, r] = rx and not inr


#: Columns of :func:`frontiers`' and :func:`settle_pool`'s per-burst tables: in ``bi`` (inputs), ``fr`` (the
#: frontiers) and ``bo`` (results).
BI_OFF, BI_RESOLVED, BI_CURSOR, BI_KEEP, BI_SRC, BI_OPEN, BI_PEND = range(7)
FR_K, FR_N, FR_SPEC, FR_IN_TIME = range(4)
BO_OPEN, BO_PEND, BO_SEL, BO_RET = range(4)


@njit(cache=True, error_model="numpy")
def frontiers(
    bi, meas, tx_end, discarded, now, in_all, oor_all, c_oor, lat, jit_max, max_age, fidx, fr,
):  # fmt: skip  # pragma: no cover - compiled
    """``bursts._decide`` of every burst of a :class:`~refpts_env.comm.bursts.BurstPool` (without a loss model or
    radio: it draws nothing), and ``_span``'s in-time test: per burst ``i`` (row ``bi[i]``: its segment, decided
    frontier, cursor, ...; ``meas[i]``: its measurement time) the new frontier ``k`` (:func:`frontier`), how many of
    its new fragments were not discarded, whether they reach a receiver (``in_all[src]``; the out-of-range ones,
    ``oor_all[src]``, count in ``c_oor``) and whether every one surely arrives by ``now``, in time, into ``fr[i]``.
    ``fidx``: scratch for one burst's fragments. Returns (the fragments decided in all: their rows to hand over, the
    latency draws the not-in-time ones need: ``n R`` each)."""
    total = n_draws = 0
    n_rx = in_all.shape[1]
    for i in range(bi.shape[0]):
        o, lo, hi, nk, s = bi[i, BI_OFF], bi[i, BI_RESOLVED], bi[i, BI_CURSOR], bi[i, BI_KEEP], bi[i, BI_SRC]
        k, n, spec, in_time = lo, 0, 0, 0
        if hi > lo:
            k, n = frontier(tx_end[o : o + nk], discarded[o : o + nk], lo, hi, now, fidx)
        if k > lo and n > 0:
            n_dst = 0
            for r in range(n_rx):
                if oor_all[s, r]:
                    c_oor[s, r] += n  # their state stays UNDECIDED: never handed over
                if in_all[s, r]:
                    n_dst += 1
            if n_dst:
                spec = 1
                f1 = k if n == k - lo else fidx[n - 1] + 1
                last = tx_end[o + f1 - 1] + lat + jit_max
                in_time = 1 if last <= now and last - meas[i] <= max_age else 0
                if not in_time:
                    n_draws += n * n_dst
        fr[i, FR_K], fr[i, FR_N], fr[i, FR_SPEC], fr[i, FR_IN_TIME] = k, n, spec, in_time
        total += k
    return total, n_draws


@njit(cache=True, error_model="numpy")
def settle_pool(
    bi, meas, fr, tx_end, discarded, state, pf, pd, pt, sizes, now, in_all, lat, js, draws, mode, max_age,
    expired, loss, dist_bin, tried, good, present, ret, deliv_p, deliv_b, newest, bo, out_d, out_nb, has_radio,
    rad_sen, rad_p,
):  # fmt: skip  # pragma: no cover - compiled
    """``bursts._settle`` of every burst of a pool after :func:`frontiers` (``fr``), in burst order: :func:`settle`
    on the views of each burst's segment, its receivers ``in_all[src]`` ascending, its latency draws the next
    ``n R`` of ``draws`` (``mode`` when not in time, none with LAT_FIXED), its hand-over heads a column-major
    (k, A) block of ``ret`` from ``bo[i, BO_RET]`` on; bursts with nothing new and nothing open are skipped.
    With the radio (``has_radio``) a burst with fragments to decide (``fr[i, FR_SPEC]``) first takes its radio
    draws, the next ``n R`` of ``draws`` (row-major (n, R): its ``rng.random((n, R))`` of ``bursts._decide``,
    before its latency draws: the stream's order), and its receivers' sensing misses and loss probabilities, the
    next ``R`` of ``rad_sen`` and ``rad_p``.
    Per burst ``bo[i]``: open pairs and pending arrivals left, receivers handed to (their receivers and bytes
    appended to ``out_d``, ``out_nb``). Returns the number of hand-overs."""
    n_b = bi.shape[0]
    a = in_all.shape[1]
    dst = np.empty(a, np.int64)
    work = np.empty(3 * a, np.int64)
    fidx = np.empty(0, np.int64)
    no_lost = np.zeros((0, 0), np.bool_)
    no_sen, no_p, no_u = np.zeros(0, np.bool_), np.zeros((0, 1)), np.zeros((0, 0))
    dp, rp, n_out, rq = 0, 0, 0, 0
    for i in range(n_b):
        o, lo, nk, s = bi[i, BI_OFF], bi[i, BI_RESOLVED], bi[i, BI_KEEP], bi[i, BI_SRC]
        n_open, n_pend = bi[i, BI_OPEN], bi[i, BI_PEND]
        k, n, spec, in_time = fr[i, FR_K], fr[i, FR_N], fr[i, FR_SPEC], fr[i, FR_IN_TIME]
        bo[i, BO_OPEN], bo[i, BO_PEND], bo[i, BO_SEL], bo[i, BO_RET] = n_open, n_pend, 0, rp
        if spec == 0 and not (n_open and k):  # nothing arrives, nothing to hand over
            continue
        r_n, f0, n_f, m = 0, 0, 0, LAT_IN_TIME
        if spec:
            n_f = n
            for r in range(a):
                if in_all[s, r]:
                    dst[r_n] = r
                    r_n += 1
            if n == k - lo:  # none discarded: a slice
                f0, fidx = lo, np.empty(0, np.int64)
            else:
                fidx = np.empty(n, np.int64)
                j = 0
                for f in range(lo, k):
                    if not discarded[o + f]:
                        fidx[j] = f
                        j += 1
                f0 = fidx[0]
                if fidx[n - 1] + 1 - f0 == n:  # contiguous after all
                    fidx = np.empty(0, np.int64)
            if not in_time:
                m = mode
        sen, p_r, u_r, radio = no_sen, no_p, no_u, False
        if has_radio and spec:
            sen, p_r = rad_sen[rq : rq + r_n], rad_p[rq : rq + r_n].reshape((r_n, 1))
            u_r = draws[dp : dp + n_f * r_n].reshape((n_f, r_n))
            rq += r_n
            dp += n_f * r_n
            radio = True
        nd = r_n * n_f if m in (LAT_UNIFORM, LAT_SAMPLES) else 0
        sa, sz = o * a, (o + nk) * a
        n_open2, n_pend2, n_sel = settle(
            tx_end[o : o + nk], f0, fidx, n_f, lat, js, draws[dp : dp + nd], m, no_lost, False, sen, p_r,
            u_r, radio, meas[i], max_age, now, dst[:r_n], state[sa:sz].reshape((a, nk)).T, pf[sa:sz],
            pd[sa:sz], pt[sa:sz], n_pend, s, expired, loss, dist_bin, tried, good, n_open, k, sizes[o : o + nk],
            present, ret[rp : rp + k * a].reshape((a, k)).T, work, deliv_p, deliv_b, newest,
        )  # fmt: skip
        dp += nd
        rp += k * a
        bo[i, BO_OPEN], bo[i, BO_PEND], bo[i, BO_SEL] = n_open2, n_pend2, n_sel
        for j in range(n_sel):
            d = work[2 * a + j]
            out_d[n_out] = d
            out_nb[n_out] = work[a + d]
            n_out += 1
    return n_out


@njit(cache=True)
def _waits(q, q_c, q_e, q_off, discarded):  # pragma: no cover - compiled
    """``Burst.has_waiting`` of queue entry ``q`` (a pooled burst)."""
    b = q_off[q]
    for f in range(q_c[q], q_e[q]):  # noqa: SIM110  (a loop numba compiles, stopping at the first)
        if not discarded[b + f]:
            return True
    return False


@njit(cache=True, error_model="numpy")
def prepare_pooled(
    q_st, q_c, q_e, q_off, q_offered, q_meas, q_air, discarded, tx_end, busy, t, stretch, per_byte, capacity, lat,
    pre, max_age, expired_tx, head,
):  # fmt: skip  # pragma: no cover - compiled
    """``scheduler._rows``' loop of ``_heads`` and ``_drop_hopeless`` over queues of pooled bursts (entries as for
    :func:`gather`, ``q_air`` their smallest on-air size), then its cap: the hopeless bursts' waiting fragments
    discarded in the pool and counted in ``expired_tx``, each station's queue head (``head[s]``: its first entry the
    Python trims would keep) moved on, until a pass drops nothing. Returns (rows: whether some row can start by ``t``,
    the cap per station, -1 for all, whether the queues need a trim)."""
    n_q = q_st.size
    for q in range(n_q - 1, -1, -1):
        head[q_st[q]] = q
    trim = False
    while True:
        hmin = min_air = np.inf
        have = False
        prev = -1
        for q in range(n_q):  # _heads: each station's first entry with a fragment waiting
            s = q_st[q]
            if s == prev or q < head[s] or not _waits(q, q_c, q_e, q_off, discarded):
                continue
            prev = s
            if q_air[q] < min_air:
                min_air = q_air[q]
            if not have or q_offered[q] < hmin:
                hmin = q_offered[q]
            have = True
        if not have:
            return False, 0, trim
        start0 = busy
        if hmin > start0:
            start0 = hmin
        if start0 > t:
            return False, 0, trim
        base = start0 + lat + pre - max_age
        dropped = touched = False
        for q in range(n_q):  # _drop_hopeless
            s = q_st[q]
            if q < head[s] or q_meas[q] >= base + q_air[q] * (per_byte * stretch[s]):
                continue
            c, e, b = q_c[q], q_e[q], q_off[q]
            if e <= c:
                continue
            n = e - c
            for f in range(c, e):
                if discarded[b + f]:
                    n -= 1
            if n == 0:
                touched = True
                continue
            for f in range(c, e):
                discarded[b + f] = True
                tx_end[b + f] = -np.inf
            expired_tx[s] += n
            dropped = True
        if not (dropped or touched):
            break
        trim = True
        for q in range(n_q):  # the trim: heads with nothing waiting go (a pass that changed nothing ends the loop)
            s = q_st[q]
            if q == head[s] and not _waits(q, q_c, q_e, q_off, discarded):
                head[s] = q + 1 if q + 1 < n_q and q_st[q + 1] == s else n_q
                dropped = True
        if not dropped:
            break
    svc_min = min_air * 8.0 / capacity * np.min(stretch) + pre
    if svc_min <= 0.0:
        return True, -1, trim
    x = (t - start0) / svc_min
    return True, (int(x) + 2 if x < 2.0**62 else -1), trim


@njit(cache=True, error_model="numpy")
def gather(q_st, q_c, q_e, q_off, q_offered, q_meas, cap, discarded, sizes, o):  # pragma: no cover - compiled
    """``scheduler._rows``' gathering over queues of pooled bursts only: entry ``q`` (station ``q_st[q]``, in queue
    order, stations one after the other) is a burst at pool offset ``q_off[q]`` waiting in ``[q_c[q], q_e[q])``
    less its ``discarded`` fragments. Per station, entry after entry, the first ``cap - got`` waiting fragments
    (all with ``cap < 0``) while ``got < cap`` (``got``: the station's rows so far); an entry with none is skipped.
    Returns the rows' station, on-air size (``sizes + o`` as a float), offer and measurement times, item number and
    fragment, and each entry's item number (-1: none of its rows)."""
    n_q = q_st.size
    total = 0
    for q in range(n_q):
        total += q_e[q] - q_c[q] if q_e[q] > q_c[q] else 0
    st = np.empty(total, np.int64)
    air = np.empty(total)
    off = np.empty(total)
    meas = np.empty(total)
    item = np.empty(total, np.int64)
    frag = np.empty(total, np.int64)
    q_item = np.full(n_q, -1, np.int64)
    m = 0
    n_items = 0
    got = 0
    prev = -1
    for q in range(n_q):
        s = q_st[q]
        if s != prev:
            prev, got = s, 0
        if cap >= 0 and cap - got <= 0:
            continue
        b = q_off[q]
        m0 = m
        for f in range(q_c[q], q_e[q]):
            if cap >= 0 and m - m0 >= cap - got:
                break
            if discarded[b + f]:
                continue
            st[m] = s
            air[m] = float(sizes[b + f] + o)
            off[m] = q_offered[q]
            meas[m] = q_meas[q]
            item[m] = n_items
            frag[m] = f
            m += 1
        if m > m0:
            q_item[q] = n_items
            n_items += 1
            got += m - m0
    return st[:m], air[:m], off[:m], meas[:m], item[:m], frag[:m], q_item


#: :func:`prepare_serve`'s outcomes: no row can start by ``t``; the rows were served (SERVE_RAN_OUT and SERVE_TOUCHED
#: as :func:`serve_pooled` gives them, in the result's bits); rows gathered for the caller's walk; no row gathered.
PS_NO_ROWS, PS_SERVED, PS_ROWS, PS_NOT_GATHERED = 0, 1, 2, 3


@njit(cache=True, error_model="numpy")
def prepare_serve(
    q_st, q_c, q_e, q_off, q_offered, q_meas, q_air, q_item_n, discarded, tx_end, sizes, o, k, busy_until,
    last_served, t, stretch, per_byte, capacity, lat, pre, max_age, min_svc, min_rows, expired_tx, n_st,
    alive, rows_of, lo, hi, ptr, act, still, out_r, out_s, out_e, ist, fst, gi, gb, gf, frag_p, start_p, end_p,
    sent_p, sent_b, airtime, last_end,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`prepare_pooled`, :func:`gather` and :func:`serve_pooled` of server ``k`` in one call: what
    ``scheduler._rows_prepared`` then ``scheduler._serve`` do with rows of pooled bursts. The rows' service times
    are ``_serve``'s ``air * per_byte * stretch[st] + pre`` (the same operations, element by element); when fewer
    than ``min_rows`` were gathered or the smallest is not above ``min_svc`` the rows go back to the caller's walk
    (PS_ROWS), as ``_serve`` decides. The work arrays hold at least every waiting fragment's row and ``q_item_n``
    items; ``hi`` is also :func:`prepare_pooled`'s ``head``. Returns (outcome, :func:`serve_pooled`'s result, whether
    the queues need a trim, the cap, and :func:`gather`'s rows and items, empty unless PS_ROWS)."""
    e_i, e_f = np.empty(0, np.int64), np.empty(0)
    rows, cap, trim = prepare_pooled(
        q_st, q_c, q_e, q_off, q_offered, q_meas, q_air, discarded, tx_end, busy_until[k], t, stretch, per_byte,
        capacity, lat, pre, max_age, expired_tx, hi,
    )  # fmt: skip
    if not rows:
        return PS_NO_ROWS, 0, trim, cap, e_i, e_f, e_f, e_f, e_i, e_i, e_i, e_f
    st, air, off, meas, item, frag, q_item = gather(q_st, q_c, q_e, q_off, q_offered, q_meas, cap, discarded, sizes, o)
    n = st.size
    if n == 0:
        return PS_NOT_GATHERED, 0, trim, cap, e_i, e_f, e_f, e_f, e_i, e_i, e_i, e_f
    svc = np.empty(n)
    fast = n >= min_rows
    for i in range(n):
        svc[i] = air[i] * per_byte * stretch[st[i]] + pre
        if not svc[i] > min_svc:  # (a NaN too: numpy's min would be NaN)
            fast = False
    if not fast:
        return PS_ROWS, 0, trim, cap, st, air, off, meas, item, frag, q_item, svc
    ni = 0
    for q in range(q_item.size):
        if q_item[q] >= 0:
            ni += 1
    res = serve_pooled(
        t, svc, meas, lat, max_age, st, off, air, item, frag, q_st, q_off, q_c, q_e, q_meas, q_item, discarded,
        tx_end, sizes, o, k, busy_until, last_served, n_st, alive[:n], rows_of[:n], lo, hi, ptr, act, still,
        out_r[:n], out_s[:n], out_e[:n], ist, fst, gi[:ni], gb[: ni + 1], gf[: 2 * ni], frag_p[:n], start_p[:n],
        end_p[:n], sent_p, sent_b, airtime, last_end, expired_tx,
    )  # fmt: skip
    return PS_SERVED, res, trim, cap, e_i, e_f, e_f, e_f, e_i, e_i, e_i, e_f
