"""Cost of worlds: generation, the reachability map, geodesic queries and start/goal sampling.

Prints, all measured in this run:

(a) home generation time per world, median and max over ``--seeds`` training seeds (target < 1 s);
(b) WorldMap build time (raster + clearance + free space + components) per world;
(c) geodesic query time: cold (a new start, one 16-neighbour Dijkstra over the home) and warm
    (the start's distance field is cached);
(d) sampler time per start/goal pair (geodesic included) for the paper's bands 2-5, 5-8, 8-10 m;
(e) the named test worlds' free floor area and room count.

Run: ``.venv/bin/python benchmarks/bench_world.py [--seeds 20] [--pairs 20]``
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from sim_bridge.worlds.generate import generate_world, named_world
from sim_bridge.worlds.reachability import WorldMap, area_m2, sample_start_goal
from sim_bridge.worlds.splits import TEST_WORLDS, TRAIN_SEEDS

BANDS = [(2.0, 5.0), (5.0, 8.0), (8.0, 10.0)]


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:8.2f} ms"


def _generation(seeds: list[int]) -> list[WorldMap]:
    gen, build, maps = [], [], []
    for seed in seeds:
        t0 = time.perf_counter()
        world = generate_world(seed)
        t1 = time.perf_counter()
        maps.append(WorldMap(world))
        t2 = time.perf_counter()
        gen.append(t1 - t0)
        build.append(t2 - t1)
    print(f"(a) generate_world      median {_ms(statistics.median(gen))}   max {_ms(max(gen))}")
    print(f"(b) WorldMap build      median {_ms(statistics.median(build))}   max {_ms(max(build))}")
    return maps


def _geodesics(maps: list[WorldMap], pairs: int) -> None:
    rng = np.random.default_rng(0)
    cold, warm = [], []
    for wmap in maps:
        for task in sample_start_goal(wmap, rng, (5.0, 10.0), n=max(1, pairs // len(maps))):
            wmap.clear_cache()  # as for a new start: force a fresh Dijkstra
            t0 = time.perf_counter()
            wmap.geodesic(task.start, task.goal)
            t1 = time.perf_counter()
            wmap.geodesic(task.start, task.goal)
            t2 = time.perf_counter()
            cold.append(t1 - t0)
            warm.append(t2 - t1)
    print(f"(c) geodesic cold       median {_ms(statistics.median(cold))}   max {_ms(max(cold))}")
    print(f"    geodesic warm       median {_ms(statistics.median(warm))}")


def _sampler(maps: list[WorldMap], pairs: int) -> None:
    rng = np.random.default_rng(1)
    for band in BANDS:
        times = []
        for wmap in maps:
            t0 = time.perf_counter()
            sample_start_goal(wmap, rng, band, n=pairs)
            times.append((time.perf_counter() - t0) / pairs)
        label = f"{band[0]:g}-{band[1]:g} m"
        print(f"(d) sampler {label:9}   median {_ms(statistics.median(times))} per pair")


def _test_worlds() -> None:
    for name, spec in TEST_WORLDS.items():
        world = named_world(name)
        print(
            f"(e) {name}  {area_m2(world):6.1f} m^2 (target {spec.area_m2:g}), "
            f"{len(world.rooms)} rooms (target {spec.rooms}), {world.size_m[0]:g} x "
            f"{world.size_m[1]:g} m, mirrors {spec.mirrors}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="training worlds to time")
    parser.add_argument("--pairs", type=int, default=20, help="start/goal pairs per band")
    args = parser.parse_args()
    seeds = [TRAIN_SEEDS.start + 7919 * k for k in range(args.seeds)]
    # Load (or compile) the numba kernel outside the timings.
    sample_start_goal(WorldMap(generate_world(seeds[0])), np.random.default_rng(0), (2.0, 5.0))
    maps = _generation(seeds)
    _geodesics(maps, args.pairs)
    _sampler(maps, args.pairs)
    _test_worlds()


if __name__ == "__main__":
    main()
