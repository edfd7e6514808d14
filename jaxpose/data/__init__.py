"""Data: BOP reader/writer (`bop`), built-in objects (`objects`), synthetic scenes
(`synthetic`), augmentation (`augment`), PPN / MARN training targets (`targets`), the
batching loader (`loader`) and a config's datasets and augmentation (`datasets`). Submodules
are imported on demand (numpy/OpenCV; only `targets`, `synthetic` rendering and `loader` touch
JAX)."""
