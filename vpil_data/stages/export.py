"""``vpil export``: a pool as a Minari dataset or as an MCAP log, outside the store."""

from __future__ import annotations

from pathlib import Path

from vpil_data.errors import InputError
from vpil_data.formats import mcap_log, minari_export, pool_hdf5
from vpil_data.formats.mcap_scene import McapScene
from vpil_data.kinds import Pool


def export(pool: Pool, format_name: str, directory: Path, scene: McapScene | None = None) -> Path:
    """Write the pool into ``directory``; return what was written (never overwrites). An MCAP
    log carries the body poses and frames ``scene`` asks for (default none)."""
    scene = scene or McapScene()
    scene.validate(logged=format_name == "mcap", log_option="the mcap format")
    pool.store.refuse_output_inside(directory, "the export folder")
    trajectories = pool.trajectories_file
    env = pool.env
    if scene.drawn:
        scene.check(env)  # an env whose episodes cannot be replayed fails before anything is written
    if format_name == "minari":
        made = env.make()
        try:
            return minari_export.export_minari(
                trajectories, directory, minari_export.minari_dataset_id(pool.name, pool.version),
                observation_space=made.observation_space, action_space=made.action_space,
                env_id=env.env_id, env_kwargs=dict(env.kwargs), algorithm_name="vpil demonstrators (PPO)",
                description=f"vpil pool {pool.ref}: {pool.metrics.episodes} episodes from demonstrators "
                            f"{pool.config['demonstrators']} ({', '.join(pool.metrics.tiers)})",
            )
        finally:
            made.close()
    if format_name == "mcap":
        directory.mkdir(parents=True, exist_ok=True)
        target = directory / f"{pool.name}-{pool.version}.mcap"
        mcap_log.write_episodes(target, pool_hdf5.iter_episodes(trajectories), env_id=env.env_id,
                                dt=env.describe().dt, metadata={"pool": pool.ref}, scene=scene, env=env)
        return target
    raise InputError(f"unknown export format {format_name!r}: use minari or mcap")
