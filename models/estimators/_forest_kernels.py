"""Compiled walk of ``models.estimators.forest.FlatForest``: every tree of the forest in one table,
leaf values accumulated per row, and the depth-first layout that puts a left child in the next slot.
scikit-learn's own walk is the reference the tests compare with.
"""

from __future__ import annotations

import numpy as np

from models._jit import cgutils, intrinsic, ir, njit, types


@intrinsic
def _prefetch(typingctx, arr, idx):
    """Hint the CPU to load the cache line of ``arr.ravel()[idx]`` (LLVM's prefetch: read, keep in all
    levels); no effect on results. The forest's walk issues it for a lane's next node, so the load
    overlaps the other lanes' steps instead of stalling when the lane comes round again."""
    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                            "llvm.prefetch.p0i8")
        ptr = builder.bitcast(builder.gep(ary.data, [args[1]]), i8p)
        builder.call(fn, [ptr, ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return types.void(arr, idx), codegen


@njit(cache=True, nogil=True)
def forest_accumulate(X, words, thr, e16, e32, roots, out, block, rows_per_pass, shift, cbits, wide):
    """out[i] += leaf value of row i in every tree of a ``models.estimators.forest.FlatForest`` table;
    returns the number of walks that left the table (0 for a table ``FlatForest`` built).

    words / thr / e16 / e32: the table's flat uint32 / float32 / uint16 / int32 views (slot s is words
    2s, 2s + 1). ``rows_per_pass`` rows (64: 400 kB of shape contexts, in L2) walk every tree before the
    next rows start; each row adds its trees in tree order, so the sums are scikit-learn's. (All rows per
    tree keeps a tree in cache but streams every row's features from memory per tree: slower on a
    frame's rows, whose neighbours are neighbouring voxels with similar paths.) ``block`` lanes walk a
    tree at once, one step each in turn, each prefetching its next node: a walk is a chain of dependent
    loads from a table of MBs, so the lanes' loads overlap; a lane whose row reached its leaf adds it and
    takes the next row (no lane idles while a deeper row finishes).

    Every index is checked before it is used, whatever the table holds: a root, a next node or a leaf's
    entries past the table, a split feature past the row, a class past ``out``'s columns, a weight <= 0
    or a negative count ends that walk and is counted instead (a walk only moves forward, so every walk
    ends). Indices are unsigned (no negative index wraparound)."""
    n, D = X.shape
    n_classes = out.shape[1]
    Xf = X.reshape(-1)
    n_slots = np.uint64(words.shape[0] // 2)
    n16, n32 = np.uint64(e16.shape[0]), np.uint64(e32.shape[0])
    uD = np.uint64(D)
    lane_node = np.empty(block, np.uint64)
    lane_row = np.empty(block, np.int64)
    one, two, four = np.uint64(1), np.uint64(2), np.uint64(4)
    fmask = np.uint64((1 << (shift - 1)) - 1)
    ushift, nbit = np.uint64(shift), np.uint64(shift - 1)
    cmask = (1 << cbits) - 1
    bad = 0
    for r0 in range(0, n, rows_per_pass):
        r1 = min(n, r0 + rows_per_pass)
        for t in range(roots.shape[0]):
            if roots[t] < 0 or np.uint64(roots[t]) >= n_slots:
                bad += r1 - r0
                continue
            root = np.uint64(roots[t])
            nxt_row = r0
            active = 0
            for k in range(block):
                if nxt_row < r1:
                    lane_row[k] = nxt_row
                    lane_node[k] = root
                    nxt_row += 1
                    active += 1
                else:
                    lane_row[k] = -1
            while active > 0:
                for k in range(block):
                    r = lane_row[k]
                    if r < 0:
                        continue
                    nd = lane_node[k]
                    meta = np.uint64(words[two * nd + one])
                    delta = meta >> ushift
                    f = meta & fmask
                    done = delta == 0
                    if not done and f >= uD:                # a split past the row: not a walk of this input
                        bad += 1
                        done = True
                    elif done:                              # at its leaf: add it, take the next row
                        den = np.float64(np.int32(words[two * nd]))
                        if den <= 0:
                            bad += 1
                        elif wide:
                            b = two * nd + two
                            stop = b + meta
                            if stop > n32:
                                bad += 1
                                stop = n32
                            for j in range(b, stop):
                                e = np.int64(e32[j])
                                c = e & cmask
                                if e < 0 or c >= n_classes:
                                    bad += 1
                                else:
                                    out[r, c] += np.float64(e >> cbits) / den
                        else:
                            b = four * nd + four
                            stop = b + meta
                            if stop > n16:
                                bad += 1
                                stop = n16
                            for j in range(b, stop):
                                e = np.int64(e16[j])
                                c = e & cmask
                                if c >= n_classes:
                                    bad += 1
                                else:
                                    out[r, c] += np.float64(e >> cbits) / den
                    else:
                        x = Xf[np.uint64(r * D) + f]
                        # branch-free: right if x > t, or x is NaN and missing values go right
                        go = (x > thr[two * nd]) | ((x != x) & (((meta >> nbit) & one) == 0))
                        nd = nd + one + np.uint64(go) * (delta - one)
                        if nd < n_slots:
                            lane_node[k] = nd
                            _prefetch(words, two * nd)
                            continue
                        bad += 1                            # the next node is past the table
                    if nxt_row < r1:
                        lane_row[k] = nxt_row
                        lane_node[k] = root
                        nxt_row += 1
                    else:
                        lane_row[k] = -1
                        active -= 1
    return bad


@njit(cache=True, nogil=True)
def forest_layout(left, right, size, roots, n_nodes):
    """Depth-first slot of every node (left subtree first, node ``size`` slots long) and each tree's
    depth, for ``models.estimators.forest.FlatForest``: a node's left child is then its next slot.

    Returns (pos (N,) slot or -1 if unreachable, depth (T,), total slots), or total = -1 when a node is
    reached twice or a root or child is outside 0 .. N - 1 (the trees are not trees)."""
    pos = np.full(n_nodes, -1, np.int64)
    depth = np.zeros(roots.shape[0], np.int64)
    if left.shape[0] < n_nodes or right.shape[0] < n_nodes or size.shape[0] < n_nodes:
        return pos, depth, -1
    stack = np.empty(n_nodes + 1, np.int64)
    lvl = np.empty(n_nodes + 1, np.int64)
    cur = 0
    for t in range(roots.shape[0]):
        stack[0], lvl[0] = roots[t], 0
        sp = 1
        while sp > 0:
            sp -= 1
            nd, d = stack[sp], lvl[sp]
            if nd < 0 or nd >= n_nodes or pos[nd] >= 0 or sp + 2 > n_nodes + 1:
                return pos, depth, -1
            pos[nd] = cur
            cur += size[nd]
            if left[nd] < 0 or right[nd] < 0:
                depth[t] = max(depth[t], d)
                continue
            stack[sp], lvl[sp] = right[nd], d + 1
            stack[sp + 1], lvl[sp + 1] = left[nd], d + 1
            sp += 2
    return pos, depth, cur


@njit(cache=True, nogil=True)
def forest_fill(left, right, feature, tbits, nan_left, roots, per_leaf, entry_cls, entry_num, den, pos, table, e16,
                shift, cbits, wide, n_features):
    """Write every node of a ``models.estimators.forest.FlatForest`` into ``table`` ((S, 2) int32; ``e16`` its
    uint16 view) at its ``forest_layout`` slot ``pos``: an inner node [threshold bits (``tbits``: the float32
    thresholds' int32 bits), right offset << shift
    | missing flag << (shift - 1) | feature], a leaf [weight, entries] and its entries count << cbits | class
    in the next slots (uint16, or int32 when ``wide``). Leaves, their entries and weights are in node order.

    Returns 0, or 1 when an inner node's children are not after it inside its own tree or its feature,
    missing flag or threshold is not one scikit-learn's walk takes the same way (nothing is written past
    the table either way), 2 when a right offset does not fit its bits."""
    n = left.shape[0]
    n_slots = table.shape[0]
    e32 = table.reshape(-1)
    n_trees = roots.shape[0]
    limit = np.int64(1) << (31 - shift)
    leaf = 0
    entry = 0
    for t in range(n_trees):
        end = n if t + 1 == n_trees else roots[t + 1]
        for i in range(roots[t], end):
            s = pos[i]
            if left[i] < 0:                                   # a leaf: weight, count, entries
                k = per_leaf[leaf]
                if s >= 0:
                    if s + 1 + ((k + 1) // 2 if wide else (k + 3) // 4) > n_slots:
                        return 1
                    table[s, 0] = np.int32(den[leaf])
                    table[s, 1] = np.int32(k)
                    for q in range(k):
                        e = (np.int64(entry_num[entry + q]) << cbits) | np.int64(entry_cls[entry + q])
                        if wide:
                            e32[2 * s + 2 + q] = np.int32(e)
                        else:
                            e16[4 * s + 4 + q] = np.uint16(e)
                leaf += 1
                entry += k
                continue
            a, b = left[i], right[i]
            if min(a, b) <= i or max(a, b) >= end or feature[i] < 0 or feature[i] >= n_features \
                    or nan_left[i] > 1 or (tbits[i] & 0x7F800000) == 0x7F800000:      # inf or NaN
                return 1
            if s < 0:
                continue
            delta = np.int64(pos[b] - s)
            if delta <= 0 or delta >= limit:
                return 2
            table[s, 0] = tbits[i]
            table[s, 1] = np.int32((delta << shift) | (np.int64(nan_left[i]) << (shift - 1)) | np.int64(feature[i]))
    return 0
