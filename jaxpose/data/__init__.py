"""Data: BOP reader/writer (`bop`), built-in objects (`objects`), synthetic scenes
(`synthetic`), augmentation (`augment`), PPN / MARN training targets (`targets`) and the
batching loader (`loader`). Submodules are imported on demand (numpy/OpenCV; only `targets`,
`synthetic` rendering and `loader` touch JAX)."""
