"""`asa-index build`: embed a gallery into a new index directory, resumably, on one or several processes.

The job is split into partitions of consecutive records. Each finished partition's descriptors are saved in
a work folder beside the output (keyed by a hash of the plan), so a re-run after an interruption embeds only
what is missing. Under torchrun each rank embeds the partitions p with p % world_size == rank; batches never
cross a partition, so a partition's descriptors do not depend on how many processes ran. Rank 0 then
assembles the index in a temporary sibling directory and swaps it in: readers see the old index or the
new one, never a half-written one.

`options.BuildOptions` is what a build is asked to do; one module per stage, run in order by
`runner.build_index` on one `plan.BuildRun`:

- `plan`: the records, their partitions, the checks made before embedding, the plan hash, the work folder;
- `embedding`: the rank's unfinished partitions embedded and saved, then all of them read back;
- `assemble`: the FAISS index trained, filled and measured, and published with its gallery table.
"""
