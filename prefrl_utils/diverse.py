"""`--query-selection diverse`: of the most disputed candidate pairs, a batch spread over state space by k-center,
as B-Pref's kcenter_disagree (Lee et al. 2021), so that one batch does not ask the same situation many times."""

import math

import torch

from prefrl_utils import fail


def check_args(args):
    if not 1 <= args.diverse_multiplier <= args.candidate_multiplier:
        fail(
            f"--diverse-multiplier {args.diverse_multiplier} must be between 1 and --candidate-multiplier "
            f"{args.candidate_multiplier}: the pairs it keeps are taken from the candidates"
        )


def most_disputed(variance, num_pairs: int):
    """Indices of the `num_pairs` candidate pairs of highest `variance`, most disputed first."""
    return variance.topk(min(len(variance), num_pairs)).indices


def pick_diverse(variance, seg_obs, num_queries, diverse_multiplier, asked_obs=None):
    """prefppo_continuous.py's: keeps the diverse_multiplier x num_queries pairs of highest `variance`, then picks the
    batch from them by k-center, away from each other and from the pairs already asked (`asked_obs`, (m, 2, L, D))."""
    disputed = most_disputed(variance, diverse_multiplier * num_queries)
    # a pair's features: both segments' states, each observation dimension scaled by its std over the candidates
    seg_obs = seg_obs.nan_to_num()  # the absorbing state: 0
    scale = seg_obs[disputed].flatten(0, -2).std(0).clamp_min(1e-6)
    features = (seg_obs[disputed] / scale).flatten(1)
    asked = features[:0] if asked_obs is None else (asked_obs.nan_to_num().to(seg_obs.device) / scale).flatten(1)
    return disputed[k_center_greedy(features, num_queries, asked)].cpu()


def pick_diverse_frames(variance, pool, candidates, num_queries, diverse_multiplier, batch_size):
    """prefa2c_atari.py's: keeps the diverse_multiplier x num_queries pairs of highest `variance`, then picks the batch
    from them by k-center on `frame_pair_features`. The pairs' frames are cut from the pool at their `candidates`
    starts a batch at a time, to bound the memory."""
    disputed = most_disputed(variance, diverse_multiplier * num_queries)
    batches = candidates[disputed].split(batch_size)
    features = torch.cat([frame_pair_features(pool.cut(batch).obs) for batch in batches])
    return disputed[k_center_greedy(features, num_queries, features[:0])]


def frame_pair_features(seg_frames):
    """A pair's place in state space, for k-center: each segment's mean frame, average-pooled to 21x21 and scaled to
    [0, 1]; uint8 (n, 2, L + 3, 84, 84) -> (n, 2 x 441). Whole segments would be 2 x 28 x 84 x 84 numbers a pair."""
    mean_frames = seg_frames.float().mean(2) / 255.0
    return torch.nn.functional.avg_pool2d(mean_frames, 4).flatten(1)


def k_center_greedy(features, num_picks, centers):
    """Greedy farthest-point selection (k-center, Sener and Savarese 2018, as in B-Pref): each pick is the point
    farthest, in Euclidean distance, from the centers and the earlier picks; with no centers the first is point 0."""
    if len(centers):
        nearest = torch.cdist(features, centers).min(1).values
    else:
        nearest = features.new_full((len(features),), math.inf)
    picks = []
    for _ in range(min(num_picks, len(features))):
        picks.append(int(nearest.argmax()))
        nearest = torch.minimum(nearest, (features - features[picks[-1]]).norm(dim=1))
    return torch.tensor(picks, dtype=torch.long)
