"""``bms-node fleet``: ``evaluate`` over many logs as Dask tasks (issue 27).

:mod:`~bms_node.fleet.inputs` turns inputs and a manifest into one :class:`LogSpec` per
log, :mod:`~bms_node.fleet.task` is the task that scores one log, :mod:`~bms_node.fleet.engine`
runs the tasks on a Dask cluster, :mod:`~bms_node.fleet.report` writes the summary and the
fleet report.
"""
