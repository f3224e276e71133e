"""The bundle contract: the manifest model and reader (`manifest`), the strategies that
combine members (`aggregation`), and the writers of format 1 (`stacked`) and format 2
(`heterogeneous`). The service imports the read side only; the writers need onnx."""
