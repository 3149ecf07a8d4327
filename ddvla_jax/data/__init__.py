"""Data: OpenVLA LIBERO RLDS reading/writing (`rlds`, the entry over `spec`, `writer`, `reader`,
`tfrecord`, `protowire`), episode sources (`source`), normalization stats (`stats`), chunk windows and
the resumable iterator (`pipeline`), on-device augmentation (`augment`)."""
from ddvla_jax.data.pipeline import DataIterator, InMemoryEpisodes, WindowDataset, as_source, make_iterator
from ddvla_jax.data.source import EpisodeSource
from ddvla_jax.data.rlds import DatasetSpecError, RLDSDataset, open_dataset, write_episodes
from ddvla_jax.data.stats import compute_stats, get_stats, load_stats, noop_keep_mask, save_stats
