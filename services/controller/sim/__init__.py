"""The ALFRED-scene simulator: the controller's world backend where AI2-THOR cannot run.

`knowledge` builds what a floor plan holds from the data directory; `world` keeps the state
and applies ALFRED's twelve primitive actions; `render` draws egocentric depth and instance
segmentation; `agent` is the only face a runtime agent sees; `oracle` and `goals` score."""
