"""
The benchmark's study probes: one change each from an algorithm's settings, and the suites that ran them, so that
every kept run under ``benchmark_results/`` can be made (and reported) again. They are research, not part of the
package: ``register()`` adds them to the benchmark's algorithms and suites in this process, and the runner sends
each run its algorithm's spec, so they run on any Ray worker. The command line is the benchmark's::

    python studies/probes.py --suite probes --out benchmark_results/probes --minari-root benchmark_results/minari
    python studies/probes.py --suite awr --out benchmark_results/awr --minari-root benchmark_results/minari \\
        --datasets hopper-medium-replay --algos vadt-notime vadt-ends
    python studies/probes.py --suite awr-goal --out benchmark_results/awr --minari-root benchmark_results/minari
    python studies/probes.py --suite awr-markov --out benchmark_results/awr --minari-root benchmark_results/minari \\
        --seeds 6 --algos vadt-markov iql-b256

The suites:

- ``probes``: the cpu suite's hopper medium-replay with a 60k-step critic: what a longer-trained critic changes for
  IQL and for V-ADT with and without its history (``vadt-context1``), prompt and timestep embedding;
- ``awr``: the AWR screen, one change at a time from V-ADT's defaults of when it began (segment starts drawn,
  ``vadt-start``), at the cpu suite's budget and critics (``studies/awr_screen.py`` prints its rows);
- ``awr-goal``: the same questions for G-ADT on the mazes (the clock, segment ends, the context's past actions);
- ``awr-markov``: the transformer as a Markov actor at the budget of IQL's actor in d3rlpy, one part at a time.

``register()`` also gives the ``cpu`` suite back the rows it kept from before segment ends (and G-ADT's context
without past actions) became the defaults, ``vadt-start``, ``gadt-ends`` and ``gadt-start``, so that
``python studies/probes.py --suite cpu --report-only`` (or ``--results-md RESULTS.md``) reports them beside the
defaults' rows.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from typing import Any

from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, AlgorithmSpec

#: The AWR screen's probes are one change each from V-ADT's defaults of when the screen began, segment starts drawn
#: (``vadt-start``), so that their kept runs keep their meaning.
_FROM_STARTS: dict[str, Any] = {"segment_anchor": "start"}
#: G-ADT's defaults of when its screen ran: drawn starts and the past actions in the context.
_GADT_SCREEN: dict[str, Any] = {"segment_anchor": "start", "context_actions": True}


def _vadt(description: str, kwargs: dict[str, Any] | None = None, **policy_kwargs: Any) -> AlgorithmSpec:
    return AlgorithmSpec("sb3_adt.vadt:VADT", kwargs=kwargs or {}, policy_kwargs=policy_kwargs, description=description)


def _gadt(description: str, kwargs: dict[str, Any], **policy_kwargs: Any) -> AlgorithmSpec:
    return AlgorithmSpec("sb3_adt.gadt:GADT", kwargs=kwargs, policy_kwargs=policy_kwargs, description=description)


def _markov(description: str, kwargs: dict[str, Any] | None = None, **policy_kwargs: Any) -> AlgorithmSpec:
    """
    V-ADT's transformer as a Markov actor with IQL's actor settings (context 1, no clock, no prompt, no dropout,
    IQL's learning rate, no gradient clipping, batch 256), with ``kwargs`` and ``policy_kwargs`` changed on top.
    """
    markov = {"context_len": 1, "batch_size": 256, "learning_rate": 3e-4, "max_grad_norm": float("inf")}
    markov_policy = {"timestep_embedding": False, "prompt": "none", "dropout": 0.0}
    return _vadt(description, {**markov, **(kwargs or {})}, **{**markov_policy, **policy_kwargs})


PROBES: dict[str, AlgorithmSpec] = {
    "vadt-context1": _vadt("probe: no history (context 1)", {"context_len": 1}),
    "vadt-notime": _vadt("probe: no timestep embedding", _FROM_STARTS, timestep_embedding=False),
    "vadt-qprompt": _vadt("probe: trained on the prompt Q(s, a)", {**_FROM_STARTS, "train_prompt": "q"}),
    "vadt-ends": _vadt("probe: segment ends drawn uniformly", {"segment_anchor": "end"}),
    # V-ADT's default before segment ends were: the runs made with it keep their name beside the new default's.
    "vadt-start": _vadt("V-ADT with segment starts drawn uniformly (its default in sb3_adt 0.2.0)", _FROM_STARTS),
    "vadt-notime-ends": _vadt(
        "probe: no timestep embedding and segment ends drawn uniformly",
        {"segment_anchor": "end"},
        timestep_embedding=False,
    ),
    "vadt-selfnorm": _vadt(
        "probe: AWR weights divided by their batch sum (self-normalized)",
        {**_FROM_STARTS, "self_normalize_weights": True},
    ),
    # From today's default (drawn ends), not from the screen's starts: it was first run after ends became it.
    "vadt-b256": _vadt(
        "probe: batch 256 with the learning rate scaled with it (4e-4)", {"batch_size": 256, "learning_rate": 4e-4}
    ),
    # The same-compute half of vadt-b256: its learning rate at today's batch of 64 (also from drawn ends).
    "vadt-lr4e-4": _vadt("probe: 4x the learning rate (4e-4) at the batch of 64", {"learning_rate": 4e-4}),
    # Every step's gradient norm is above max_grad_norm (self-normalized weights trained the same network), so the
    # clipping, not the weights, sets each step's size (from drawn ends).
    "vadt-noclip": _vadt("probe: no gradient clipping (max_grad_norm=inf)", {"max_grad_norm": float("inf")}),
    "vadt-markov": _markov(
        "probe: the transformer as a Markov actor with IQL's actor settings (context 1, no clock, no prompt, no "
        "dropout, lr 3e-4, no gradient clipping, batch 256)"
    ),
    # One part of the Markov transformer each, to find the one that makes it reach the expert less often than IQL's
    # MLP actor.
    "vadt-markov-nonorm": _markov(
        "probe: the Markov transformer without the embeddings' LayerNorm", embedding_norm=False
    ),
    "vadt-markov-nowd": _markov(
        "probe: the Markov transformer without weight decay (AdamW at 0 is Adam, as IQL's actor)", weight_decay=0.0
    ),
    "vadt-markov-lr1e-4": _markov(
        "probe: the Markov transformer at the transformer's learning rate (1e-4)", {"learning_rate": 1e-4}
    ),
    "vadt-markov-1layer": _markov("probe: the Markov transformer with one block in place of three", n_layers=1),
    "vadt-markov-d256": _markov("probe: the Markov transformer at the width of IQL's MLP (d_model 256)", d_model=256),
    # The Markov transformer's reference: IQL's MLP actor at the same batch, evaluated at the same steps (so on the
    # same reset states).
    "iql-b256": replace(
        ALGORITHMS["iql"], kwargs={"batch_size": 256}, description="probe: IQL's actor at the batch of 256 (d3rlpy's)"
    ),
    "dt-ends": replace(
        ALGORITHMS["dt"],
        kwargs={"segment_anchor": "end"},
        description="probe: DT with segment ends drawn uniformly, as d3rlpy's DT",
    ),
    # G-ADT's probes of the AWR screen: one change each from its defaults of when the screen ran (drawn starts and
    # the past actions in the context, now gadt-start); drawn ends, then the context without past actions, became
    # the defaults after it (gadt-ends and gadt-noactions-ends are those steps spelled out).
    "gadt-start": _gadt(
        "G-ADT with segment starts drawn uniformly and the past actions in the context (its default in sb3_adt 0.2.0)",
        _GADT_SCREEN,
    ),
    "gadt-notime": _gadt("probe: no timestep embedding", _GADT_SCREEN, timestep_embedding=False),
    "gadt-ends": _gadt(
        "G-ADT with segment ends drawn uniformly and the past actions in the context",
        {**_GADT_SCREEN, "segment_anchor": "end"},
    ),
    "gadt-noactions": _gadt(
        "probe: no past actions in the context (context_actions=False)", {**_GADT_SCREEN, "context_actions": False}
    ),
    # Today's default spelled out (drawn ends, no past actions): run before it became the default.
    "gadt-noactions-ends": _gadt(
        "probe: no past actions in the context and segment ends drawn uniformly",
        {"segment_anchor": "end", "context_actions": False},
    ),
}

#: The cpu suite's rows of before drawn segment ends (and G-ADT's context without past actions) became the defaults,
#: kept beside the new ones in benchmark_results/cpu.
CPU_KEPT = ("vadt-start", "gadt-ends", "gadt-start")


def _suites() -> dict[str, Any]:
    """The probes' suites: the cpu suite's budget, data and critics on some of its datasets."""
    cpu = SUITES["cpu"]

    def rows(*names: str) -> dict[str, Any]:
        return {name: cpu.datasets[name] for name in names}

    return {
        "probes": replace(
            cpu,
            datasets=rows("hopper-medium-replay"),
            algorithms=("vadt", "vadt-context1", "vadt-noprompt", "vadt-notime", "iql"),
            critic_steps=60_000,
            description="about 1.5 hours on 2 cores: the cpu suite's hopper medium-replay with a 60k-step critic, "
            "for what a longer-trained critic changes for IQL and for V-ADT with and without its history, prompt "
            "and timestep embedding",
        ),
        "awr": replace(
            cpu,
            datasets=rows(
                "hopper-medium-expert", "hopper-medium-replay", "walker2d-medium-replay", "walker2d-medium-expert"
            ),
            algorithms=(
                "vadt-start",
                "vadt-notime",
                "vadt-ends",
                "vadt-notime-ends",
                "vadt-selfnorm",
                "vadt-qprompt",
                "vadt-b256",
                "vadt-lr4e-4",
                "vadt-noclip",
            ),  # fmt: skip
            seeds=1,
            description="the cpu suite's budget and critics, one change at a time from V-ADT's defaults of when the "
            "screen began (segment starts drawn, vadt-start; screened on seed 0, the baseline is the cpu suite's own "
            "vadt-start runs): what makes the AWR transformer slow at a small budget",
        ),
        "awr-goal": replace(
            cpu,
            datasets=rows("pointmaze-medium", "pointmaze-large"),
            # G-ADT and HIQL again: a HIQL critic trained now is not the cpu suite's to the bit (its runs are older
            # than several changes and were made on another kind of CPU; the MuJoCo rows' IQL critics are the same),
            # so the probes' baselines stand on the critics the probes train on.
            algorithms=("gadt-start", "hiql", "gadt-notime", "gadt-ends", "gadt-noactions", "gadt-noactions-ends"),
            seeds=3,
            description="the AWR screen's questions for G-ADT at the cpu suite's budget, beside G-ADT and HIQL on the "
            "same HIQL critics: the clock, segment ends and the context's past actions",
        ),
        "awr-markov": replace(
            cpu,
            datasets=rows("hopper-medium-expert"),
            algorithms=tuple(name for name in PROBES if name.startswith("vadt-markov")) + ("iql-b256",),
            steps=20_000,
            eval_freq=5000,
            seeds=1,
            description="the transformer as a Markov actor at the budget of IQL's actor in d3rlpy (20k steps, batch "
            "256) on the cpu suite's hopper medium-expert critic: does the network itself cost, and which of its "
            "parts?",
        ),
    }


def register() -> None:
    """Add the probes and their suites to the benchmark's (in this process), and the cpu suite's kept rows."""
    ALGORITHMS.update(PROBES)
    SUITES.update(_suites())
    cpu = SUITES["cpu"]
    SUITES["cpu"] = replace(cpu, algorithms=cpu.algorithms + tuple(a for a in CPU_KEPT if a not in cpu.algorithms))


if __name__ == "__main__":
    register()
    from sb3_adt.benchmark.__main__ import main

    sys.exit(main(sys.argv[1:], prog="python studies/probes.py"))
