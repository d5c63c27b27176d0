"""Behaviour of the graph replay buffer against a naive list of transitions."""

from __future__ import annotations

import io

import pytest
import torch

from ehcama.buffer import GraphReplayBuffer, ReplayBatch, pack_bits, unpack_bits
from ehcama.envs.obs import ReconObs

B, N, n, T, F = 3, 4, 7, 5, 6
HIDDEN = {"actor": 8, "critic1": 5, "critic2": 5}


def random_obs(g: torch.Generator, b: int = B, poi: torch.Tensor | None = None) -> ReconObs:
    def bools(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=g) < 0.5

    return ReconObs(
        uav=torch.rand(b, N, 4, generator=g),
        poi=torch.rand(b, n, 2, generator=g) if poi is None else poi.clone(),
        obs_uav=bools(b, N, N),
        obs_poi=bools(b, N, n),
        comm=bools(b, N, N),
        flat=torch.rand(b, N, F, generator=g),
    )


def random_hidden(g: torch.Generator, b: int = B, zero: bool = False) -> dict[str, torch.Tensor]:
    return {
        k: (torch.zeros(b, N, h) if zero else torch.rand(b, N, h, generator=g) * 2 - 1)
        for k, h in HIDDEN.items()
    }


def make_buffer(capacity: int = 100, **kwargs) -> GraphReplayBuffer:
    kwargs.setdefault("flat_dim", F)
    return GraphReplayBuffer(capacity, B, N, n, T, HIDDEN, **kwargs)


def feed(
    buf: GraphReplayBuffer,
    steps: int,
    seed: int = 0,
    early_done: dict[int, list[int]] | None = None,
):
    """Run a synthetic auto-resetting stream; return the reference transitions with episode ids.

    ``early_done[step]`` lists envs reset before the horizon at that step.
    """
    g = torch.Generator().manual_seed(seed)
    obs = random_obs(g)
    hidden = random_hidden(g, zero=True)
    buf.start(obs, hidden)
    episode = list(range(B))  # episode id per env
    next_id = B
    t = [0] * B
    ref = []
    for step in range(steps):
        action = torch.rand(B, N, 2, generator=g) * 2 - 1
        reward = torch.randn(B, N, generator=g)
        post_obs = random_obs(g, poi=obs.poi)  # PoIs stay put within an episode
        post_hidden = random_hidden(g)
        done = torch.tensor(
            [t[e] + 1 == T or e in (early_done or {}).get(step, []) for e in range(B)]
        )
        reset_obs = random_obs(g)
        next_obs = reset_obs.where(done, post_obs)  # auto-reset: the new episode where done
        zero = random_hidden(g, zero=True)
        next_hidden = {k: torch.where(done.view(-1, 1, 1), zero[k], post_hidden[k]) for k in HIDDEN}
        for e in range(B):
            ref.append(
                {
                    "episode": episode[e],
                    "t": t[e],
                    "obs": obs[e],
                    "action": action[e],
                    "reward": reward[e],
                    "next_obs": post_obs[e],
                    "hidden": {k: v[e] for k, v in hidden.items()},
                    "next_hidden": {k: v[e] for k, v in post_hidden.items()},
                    "last": bool(done[e]),
                }
            )
        buf.add(
            action,
            reward,
            next_obs,
            next_hidden,
            done,
            final_obs=post_obs,
            final_hidden=post_hidden,
        )
        for e in range(B):
            if done[e]:
                episode[e], next_id, t[e] = next_id, next_id + 1, 0
            else:
                t[e] += 1
        obs, hidden = next_obs, next_hidden
    return ref


def obs_fields(o: ReconObs) -> dict[str, torch.Tensor]:
    return {k: getattr(o, k) for k in ("uav", "poi", "obs_uav", "obs_poi", "comm", "flat")}


def match(batch: ReplayBatch, ref: list[dict], hidden_atol: float) -> list[dict]:
    """The reference transition of each sampled one (found by its UAV state), after checking all fields."""
    by_uav = {tuple(r["obs"].uav.flatten().tolist()): r for r in ref}
    found = []
    for i in range(len(batch)):
        r = by_uav[tuple(batch.obs.uav[i].flatten().tolist())]
        for name, value in obs_fields(batch.obs[i]).items():
            assert torch.equal(value, getattr(r["obs"], name)), name
        for name, value in obs_fields(batch.next_obs[i]).items():
            assert torch.equal(value, getattr(r["next_obs"], name)), f"next {name}"
        assert torch.equal(batch.action[i], r["action"])
        assert torch.equal(batch.reward[i], r["reward"])
        for k in HIDDEN:
            assert batch.hidden[k].dtype == torch.float32
            torch.testing.assert_close(batch.hidden[k][i], r["hidden"][k], atol=hidden_atol, rtol=0)
            torch.testing.assert_close(
                batch.next_hidden[k][i], r["next_hidden"][k], atol=hidden_atol, rtol=0
            )
        found.append(r)
    return found


@pytest.mark.parametrize("shape", [(1,), (7,), (3, 9), (2, 5, 17), (4, 8)])
def test_pack_unpack_round_trip(shape):
    x = torch.rand(*shape, generator=torch.Generator().manual_seed(1)) < 0.5
    packed = pack_bits(x)
    assert packed.dtype == torch.uint8
    assert packed.shape == (*shape[:-1], -(-shape[-1] // 8))
    assert torch.equal(unpack_bits(packed, shape[-1]), x)


def test_pack_bits_layout():
    x = torch.tensor([True, False, True] + [False] * 5 + [True])
    assert pack_bits(x).tolist() == [0b101, 1]


@pytest.mark.parametrize(("dtype", "atol"), [(torch.float32, 0.0), (torch.float16, 3e-4)])
def test_round_trip_against_reference(dtype, atol):
    buf = make_buffer(hidden_dtype=dtype)
    ref = feed(buf, steps=int(2.5 * T))  # 2.5 episodes per env
    assert len(buf) == len(ref) == B * int(2.5 * T)
    batch = buf.get(torch.arange(len(buf)))
    found = match(batch, ref, atol)
    assert len({(r["episode"], r["t"]) for r in found}) == len(ref)  # every transition exactly once
    assert batch.obs.obs_uav.dtype == torch.bool


def test_episode_end_successor_is_final_obs_and_hidden():
    buf = make_buffer(hidden_dtype=torch.float32)
    ref = feed(buf, steps=2 * T)
    batch = buf.get(torch.arange(len(buf)))
    last = batch.step == T - 1
    assert int(last.sum()) == 2 * B
    found = match(batch, ref, 0.0)
    assert all(r["last"] for r, is_last in zip(found, last.tolist(), strict=True) if is_last)
    # the successor of the last step is the terminal observation, not the next episode's start
    first_uavs = {tuple(r["obs"].uav.flatten().tolist()) for r in ref if r["t"] == 0}
    for i in last.nonzero().flatten().tolist():
        assert tuple(batch.next_obs.uav[i].flatten().tolist()) not in first_uavs
        assert batch.next_hidden["actor"][i].abs().sum() > 0  # final hidden, not the zero reset


def test_early_done_marks_length_and_keeps_unfinished_episodes():
    # env 1 is reset at steps 1..8 (episodes of length 2, 1, 1 ...) while envs 0 and 2 keep going,
    # so the ring cursor comes round to slots that envs 0 and 2 are still writing
    early = {step: [1] for step in range(1, 9)} | {11: [0, 2]}
    for steps in range(1, 4 * T):
        buf = make_buffer(capacity=2 * B * T, hidden_dtype=torch.float32)  # tight: 2 slots per env
        ref = feed(buf, steps=steps, early_done=early)
        found = match(buf.get(torch.arange(len(buf))), ref, 0.0)
        stored = [(r["episode"], r["t"]) for r in found]
        assert len(set(stored)) == len(stored)
        kept = {e for e, _ in stored}
        # stored episodes are complete, and every env's unfinished episode is kept whole
        assert set(stored) == {(r["episode"], r["t"]) for r in ref if r["episode"] in kept}
        finished = {r["episode"] for r in ref if r["last"]}
        assert {r["episode"] for r in ref} - finished <= kept
        assert len(buf) <= buf.capacity
        short = {r["episode"] for r in ref if r["last"] and r["t"] < T - 1}
        if steps == 12:  # the episodes of envs 0 and 2 cut at step 11 (length 2) are kept whole
            assert len(short & kept) >= 2


def test_ring_overwrite_keeps_newest_episodes():
    buf = make_buffer(capacity=2 * B * T)  # 6 slots: two episodes per env
    ref = feed(buf, steps=4 * T + 2)
    assert buf.num_slots == 2 * B
    assert len(buf) == B * T + 2 * B  # the 4th episodes and two steps of the 5th
    found = []
    for seed in range(5):
        found += match(buf.sample(64, torch.Generator().manual_seed(seed)), ref, 3e-4)
    episodes = {r["episode"] for r in found}
    assert min(episodes) >= 3 * B  # episodes 0 .. 3B-1 were overwritten
    assert episodes == set(range(3 * B, 5 * B))


def test_state_dict_round_trip_weights_only():
    buf = make_buffer()
    feed(buf, steps=7)
    stream = io.BytesIO()
    torch.save(buf.state_dict(), stream)
    stream.seek(0)
    state = torch.load(stream, weights_only=True)
    other = make_buffer()
    other.load_state_dict(state)
    assert len(other) == len(buf)
    a = buf.sample(32, torch.Generator().manual_seed(3))
    b = other.sample(32, torch.Generator().manual_seed(3))
    assert torch.equal(a.obs.obs_poi, b.obs.obs_poi) and torch.equal(a.next_obs.uav, b.next_obs.uav)
    assert torch.equal(a.hidden["actor"], b.hidden["actor"])
    # adding continues where the checkpoint left off
    g = torch.Generator().manual_seed(9)
    obs, hidden = random_obs(g), random_hidden(g)
    done = torch.zeros(B, dtype=torch.bool)
    other.add(torch.zeros(B, N, 2), torch.zeros(B, N), obs, hidden, done)
    assert len(other) == len(buf) + B


def test_load_state_dict_mismatch_names_field():
    buf = make_buffer()
    with pytest.raises(ValueError, match="horizon"):
        GraphReplayBuffer(100, B, N, n, T + 1, HIDDEN, flat_dim=F).load_state_dict(buf.state_dict())
    with pytest.raises(ValueError, match="hidden.actor"):
        make_buffer(hidden_dtype=torch.float32).load_state_dict(buf.state_dict())
    with pytest.raises(ValueError, match="flat_dim"):
        make_buffer(flat_dim=None).load_state_dict(buf.state_dict())


def test_sampling_is_deterministic_given_generator():
    buf = make_buffer()
    feed(buf, steps=8)
    a = buf.sample(50, torch.Generator().manual_seed(5))
    b = buf.sample(50, torch.Generator().manual_seed(5))
    c = buf.sample(50, torch.Generator().manual_seed(6))
    assert torch.equal(a.slot, b.slot) and torch.equal(a.step, b.step)
    assert torch.equal(a.obs.uav, b.obs.uav)
    assert not (torch.equal(a.slot, c.slot) and torch.equal(a.step, c.step))


def test_optional_fields_and_memory():
    flat_only = make_buffer(graphs=False)
    feed(flat_only, steps=3)
    batch = flat_only.sample(4)
    assert batch.obs.obs_uav is None and batch.next_obs.comm is None and batch.obs.flat is not None
    no_rnn = GraphReplayBuffer(100, B, N, n, T, {"actor": 0})
    g = torch.Generator().manual_seed(0)
    no_rnn.start(random_obs(g), {})
    no_rnn.add(
        torch.zeros(B, N, 2), torch.zeros(B, N), random_obs(g), {}, torch.zeros(B, dtype=torch.bool)
    )
    batch = no_rnn.sample(2)
    assert batch.obs.flat is None and batch.hidden["actor"].shape == (2, N, 0)
    assert flat_only.nbytes() < make_buffer().nbytes()
    naive = GraphReplayBuffer.naive_bytes_per_timeslot(N, n, HIDDEN)
    assert make_buffer(flat_dim=None).bytes_per_timeslot() < 0.6 * naive


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"capacity": 10}, "capacity"),
        ({"num_envs": 0}, "num_envs"),
        ({"horizon": 2.5}, "horizon"),
        ({"hidden_sizes": {"actor": -1}}, "hidden_sizes"),
        ({"hidden_sizes": [256]}, "hidden_sizes"),
        ({"act_dim": 0}, "act_dim"),
        ({"graphs": "yes"}, "graphs"),
        ({"flat_dim": 0}, "flat_dim"),
        ({"hidden_dtype": torch.int8}, "hidden_dtype"),
        ({"device": "nowhere"}, "device"),
    ],
)
def test_bad_constructor_args(kwargs, field):
    args = {
        "capacity": 100,
        "num_envs": B,
        "num_uavs": N,
        "num_pois": n,
        "horizon": T,
        "hidden_sizes": HIDDEN,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        GraphReplayBuffer(**args)


def test_bad_add_args():
    buf = make_buffer()
    g = torch.Generator().manual_seed(0)
    obs, hidden = random_obs(g), random_hidden(g)
    zeros = torch.zeros(B, dtype=torch.bool)
    with pytest.raises(RuntimeError, match="start"):
        buf.add(torch.zeros(B, N, 2), torch.zeros(B, N), obs, hidden, zeros)
    buf.start(obs, hidden)
    with pytest.raises(ValueError, match="action"):
        buf.add(torch.zeros(B, N, 3), torch.zeros(B, N), obs, hidden, zeros)
    with pytest.raises(ValueError, match="final_obs"):
        buf.add(torch.zeros(B, N, 2), torch.zeros(B, N), obs, hidden, ~zeros)
    with pytest.raises(RuntimeError, match="no timeslot"):
        buf.sample(1)
    for _ in range(T - 1):
        buf.add(torch.zeros(B, N, 2), torch.zeros(B, N), obs, hidden, zeros)
    with pytest.raises(ValueError, match="horizon"):
        buf.add(torch.zeros(B, N, 2), torch.zeros(B, N), obs, hidden, zeros)
