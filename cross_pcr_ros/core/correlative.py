"""Exhaustive turn-about-up and translation search by grid correlation.

When the up direction of both clouds agrees (gravity from an IMU, or the up implied by a
hypothesis), a pose has four degrees of freedom: a turn about up and a translation. For every turn
on an even grid of angles the translation that scores best is found at once by a
cross-correlation, through the FFT, of the source's points per cell with a likelihood field of the
target (the idea of the correlative scan matchers of 2-D SLAM, in 3-D). Features play no part, so
this finds poses that sparse feature matches miss, and the alternatives of a symmetric room that
the ambiguity check must see.

With the normals of both clouds the correlation is split by surface orientation: floors and
other horizontal surfaces, and walls in two directions (those of the target's dominant wall axes,
weighted by cos^2 and sin^2 of a wall normal's azimuth from them). A source wall point then scores
only near target walls that face its way, not at every corner it passes, so the true pose ranks
higher among a room's alternatives.

Cost: ``yaw_steps`` FFTs (three with normals) over a grid the size of the target's bounding box
plus the source's extent, with ``cell``-sized cells; the cell grows when that grid would exceed
``max_cells``.
"""

from __future__ import annotations

import numpy as np
from scipy import fft, ndimage

from .errors import InputError
from .geometry import align_vectors
from .parallel import thread_map
from .pointcloud import WORKERS, dominant_axes

#: Smallest ``max_cells``: the grid's padding alone takes several cells along each axis.
MIN_CELLS = 1000
#: A normal within this cosine of up is a horizontal surface's (floor, table, ceiling).
HORIZONTAL_COS = 0.7
#: A target cell is occupied in a channel when one of its points weighs at least this there.
CHANNEL_OCCUPIED = 0.3
#: Points of either cloud further from its median than this many times the 95th percentile
#: of that distance are strays (a driver's invalid returns): the search leaves them out.
STRAY_FACTOR = 3.0


def yaw_translation_search(source: np.ndarray, target: np.ndarray, *, up: np.ndarray,
                           cell: float, yaw_steps: int = 72, peaks_per_yaw: int = 3,
                           max_cells: int = 500_000, source_normals: np.ndarray | None = None,
                           target_normals: np.ndarray | None = None,
                           height: float | None = None, height_tolerance: float = 0.0
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Best poses over turns about ``up`` and all translations.

    :param source: (N, 3) source points [m], in a frame whose up agrees with the target's;
        strays (further from the median than :data:`STRAY_FACTOR` times the 95th percentile
        of that distance) are left out.
    :param target: (M, 3) target points [m]; strays are left out as in the source (a map
        whose parts lie that far from most of its points is best cropped first).
    :param up: (3,) the shared up direction.
    :param cell: grid cell [m]. A source point scores ``exp(-d^2 / 2)``, d the distance in cells
        from the cell it lands in to the nearest cell holding a target point: 1 on the target,
        0.61 one cell off, 0.14 two cells off. (A plain count of points within a cell of the
        target saturates in a room: most turns put nearly every point next to some wall.)
    :param yaw_steps: turns tried, evenly spaced over 360 degrees.
    :param peaks_per_yaw: best translations kept per turn (at least two cells apart).
    :param max_cells: cap on the correlation grid; the cell grows beyond it.
    :param source_normals: (N, 3), ``target_normals``: (M, 3) unit normals (sign-free); with
        both, a point scores only against target surfaces of its orientation (module notes).
    :param height: only poses that put the source frame's origin at this coordinate [m] along
        ``up`` (within ``height_tolerance`` plus one cell) are kept: a camera at a known height.
    :returns: poses (H, 4, 4) mapping source points onto the target, best first, and their
        scores (H,): the mean score of the source points, in [0, 1]. With ``height`` H is 0
        when no translation of the grid reaches it.
    :raises InputError: on empty or non-finite clouds, a non-positive cell, or normals that do
        not match their points.
    """
    S = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    Q = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    if len(S) == 0 or len(Q) == 0:
        raise InputError('the correlative search needs points in both clouds')
    if not (np.isfinite(S).all() and np.isfinite(Q).all()):
        raise InputError('the correlative search got non-finite points')
    if not cell > 0 or yaw_steps < 1 or peaks_per_yaw < 1 or not max_cells >= MIN_CELLS:
        raise InputError(f'bad search settings: cell {cell}, yaw_steps {yaw_steps}, '
                         f'peaks_per_yaw {peaks_per_yaw}, max_cells {max_cells} (at least '
                         f'{MIN_CELLS})')
    split = source_normals is not None and target_normals is not None
    if split:
        Sn = np.asarray(source_normals, dtype=np.float64).reshape(-1, 3)
        Qn = np.asarray(target_normals, dtype=np.float64).reshape(-1, 3)
        if len(Sn) != len(S) or len(Qn) != len(Q):
            raise InputError(f'the search got {len(Sn)} source and {len(Qn)} target normals for '
                             f'{len(S)} and {len(Q)} points')
    # One stray point far out, in either cloud, would size the grid: the cell would grow until
    # the room fits in a few cells, and a symmetric room's alternatives would no longer be
    # found. Points beyond STRAY_FACTOR times the 95th percentile of the distances from the
    # median point stay out of the search (only of it).
    inside = _within_reach(S)
    if not inside.all():
        S = S[inside]
        if split:
            Sn = Sn[inside]
    inside = _within_reach(Q)
    if not inside.all():
        Q = Q[inside]
        if split:
            Qn = Qn[inside]
    # Work where up is +z: turns are then about z and grids stay axis-aligned.
    U = align_vectors(up, np.array([0.0, 0.0, 1.0]))
    S, Q = S @ U.T, Q @ U.T
    centre = S.mean(axis=0)
    S = S - centre
    radius = float(np.linalg.norm(S[:, :2], axis=1).max())
    z_lo, z_hi = float(S[:, 2].min()), float(S[:, 2].max())
    t_lo, t_hi = Q.min(axis=0), Q.max(axis=0)

    def shapes(c: float) -> tuple[np.ndarray, np.ndarray]:
        n_b = np.ceil((t_hi - t_lo) / c).astype(np.int64) + 3
        n_h = int(np.ceil(2 * radius / c)) + 2
        n_a = np.array([n_h, n_h, int(np.ceil((z_hi - z_lo) / c)) + 2])
        return n_a, n_b

    n_a, n_b = shapes(cell)
    if np.prod((n_a + n_b).astype(np.float64)) > max_cells:
        cell *= (np.prod((n_a + n_b).astype(np.float64)) / max_cells) ** (1 / 3)
        n_a, n_b = shapes(cell)
        # The padding cells and a flat extent do not shrink with the cube root: grow on until
        # the grid is within the cap.
        while np.prod((n_a + n_b).astype(np.float64)) > max_cells:
            cell *= 1.05
            n_a, n_b = shapes(cell)
    b_lo = t_lo - cell
    a_lo = np.array([-radius - cell / 2, -radius - cell / 2, z_lo - cell / 2])
    size = [fft.next_fast_len(int(n)) for n in n_a + n_b]

    target_cells = np.floor((Q - b_lo) / cell).astype(np.int64)
    if split:
        Sn, Qn = Sn @ U.T, Qn @ U.T
        channels = _Channels(Qn)
        members = (channels.weights(Qn) >= CHANNEL_OCCUPIED).T  # (3, M)
    else:
        members = [slice(None)]
    field_hats = []
    for rows in members:
        occupied = np.zeros(tuple(n_b), dtype=bool)
        occupied[tuple(target_cells[rows].T)] = True
        if not occupied.any():
            # A channel without a target cell (a map with walls of one direction only) supports
            # nothing; the distance transform of an empty grid would measure to a cell beside
            # its corner.
            field = np.zeros(tuple(n_b), dtype=np.float32)
        else:
            # A likelihood field: exp(-d^2 / 2) for a cell d cells from the nearest occupied one.
            field = np.exp(-0.5 * ndimage.distance_transform_edt(~occupied) ** 2
                           ).astype(np.float32)
        field_hats.append(fft.rfftn(field, size, workers=WORKERS))

    allowed_z = None
    if height is not None:
        # The origin of the (centred) source lands at up-coordinate t_z - centre_z for a shift
        # whose translation is t (see below); shifts past the grid's end are negative.
        k = np.arange(size[2])
        shift_z = np.where(k > size[2] - n_a[2], k - size[2], k)
        origin_z = b_lo[2] + shift_z * cell - a_lo[2] - centre[2]
        allowed_z = np.abs(origin_z - float(height)) <= height_tolerance + cell
        if not allowed_z.any():
            return np.zeros((0, 4, 4)), np.zeros(0)
    min_gap = 2

    def turn(k: int) -> tuple[list[np.ndarray], list[float]]:
        # One turn's best translations; the turns run on the thread pool (the FFTs and most
        # array work release the GIL) and are joined in turn order.
        poses, scores = [], []
        angle = 2 * np.pi * k / yaw_steps
        c, s = np.cos(angle), np.sin(angle)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        idx = np.floor((S @ Rz.T - a_lo) / cell).astype(np.int64)
        idx = tuple(np.clip(idx, 0, n_a - 1).T)
        # Each point adds 1 to its cell; split, it adds its weight in each channel.
        source_weights = (channels.weights(Sn @ Rz.T).T.astype(np.float32) if split
                          else [1.0])
        product = 0
        for w, field_hat in zip(source_weights, field_hats):
            counts = np.zeros(tuple(n_a), dtype=np.float32)
            np.add.at(counts, idx, w)
            spectrum = _padded_rfftn(counts, size)
            np.conjugate(spectrum, out=spectrum)
            spectrum *= field_hat
            product = product + spectrum
        # The transform is linear: one inverse for the sum of the channels.
        corr = fft.irfftn(product, size, workers=WORKERS)
        if allowed_z is not None:
            corr[:, :, ~allowed_z] = -np.inf
        flat = corr.ravel()
        m = min(8 * peaks_per_yaw, flat.size)  # a tiny grid has fewer cells than that
        best = np.argpartition(flat, -m)[-m:]
        best = best[np.argsort(-flat[best])]
        # Shifts past the grid's end wrap around: they are the negative ones (the peaks are
        # kept apart by their shifts, so -1 and 0 are neighbours).
        d = np.stack(np.unravel_index(best, corr.shape), axis=1)
        shifts = np.where(d > np.asarray(size) - n_a, d - np.asarray(size), d)
        kept: list[np.ndarray] = []
        for f, shift in zip(best, shifts):
            if not np.isfinite(flat[f]):
                break
            if kept and (np.abs(np.asarray(kept) - shift).max(axis=1) < min_gap).any():
                continue
            kept.append(shift)
            t = b_lo + shift * cell - a_lo  # a source cell i lands on target cell i + shift
            T = np.eye(4)
            T[:3, :3] = U.T @ Rz @ U
            T[:3, 3] = U.T @ (t - Rz @ centre)
            poses.append(T)
            scores.append(flat[f] / len(S))
            if len(kept) == peaks_per_yaw:
                break
        return poses, scores

    found = thread_map(turn, range(yaw_steps))
    poses = [T for turn_poses, _ in found for T in turn_poses]
    scores = [v for _, turn_scores in found for v in turn_scores]
    if not poses:
        return np.zeros((0, 4, 4)), np.zeros(0)
    poses_arr, scores_arr = np.stack(poses), np.asarray(scores)
    order = np.argsort(-scores_arr, kind='stable')
    return poses_arr[order], scores_arr[order]


def _padded_rfftn(grid: np.ndarray, size: list[int]) -> np.ndarray:
    """``scipy.fft.rfftn(grid, size)`` of a (X, Y, Z) grid zero-padded to ``size`` (3,), to
    the same bits: each axis is transformed only over the rows that can hold a non-zero value,
    in the order that ``rfftn`` takes the axes (the last one first, then the first, then the
    second). On the search's grids about half the time (0.16 against 0.29 ms for a 15 x 15 x 9
    source grid padded to 48 x 44 x 27).

    :returns: (size[0], size[1], size[2] // 2 + 1) complex spectrum (complex64 for a float32
        grid)."""
    spectrum = fft.rfft(grid, size[2], axis=2, workers=WORKERS)
    spectrum = fft.fft(spectrum, size[0], axis=0, workers=WORKERS, overwrite_x=True)
    return fft.fft(spectrum, size[1], axis=1, workers=WORKERS, overwrite_x=True)


class _Channels:
    """Surface-orientation weights of points in a frame where up is +z (module notes).

    Horizontal surfaces go to channel 0; a wall normal at azimuth a from the target's first
    horizontal dominant axis weighs cos^2(a) in channel 1 and sin^2(a) in channel 2 (sign-free,
    as the normals of a merged LiDAR map point either way).
    """

    def __init__(self, target_normals: np.ndarray) -> None:
        walls = [axis for axis in dominant_axes(target_normals) if abs(axis[2]) < HORIZONTAL_COS]
        self._azimuth = float(np.arctan2(walls[0][1], walls[0][0])) if walls else 0.0

    def weights(self, normals: np.ndarray) -> np.ndarray:
        """(N, 3) channel weights of (N, 3) normals; each row sums to 1, except that of an
        undefined (zero) normal, which is 0 in every channel (an isolated point has no
        orientation to match)."""
        defined = np.einsum('ij,ij->i', normals, normals) > 0.25
        horizontal = (np.abs(normals[:, 2]) > HORIZONTAL_COS) & defined
        a = np.arctan2(normals[:, 1], normals[:, 0]) - self._azimuth
        wall = ~horizontal & defined
        return np.stack([horizontal, wall * np.cos(a) ** 2, wall * np.sin(a) ** 2], axis=1)


def _within_reach(points: np.ndarray) -> np.ndarray:
    """(N,) mask of the points within ``STRAY_FACTOR`` times the 95th percentile of the
    distances from the median point (the others are strays for the search's grid)."""
    reach = np.linalg.norm(points - np.median(points, axis=0), axis=1)
    return reach <= STRAY_FACTOR * np.percentile(reach, 95)
