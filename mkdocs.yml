site_name: cot-gym
site_description: >-
  Fast flow-matching robot policies with conditional optimal transport couplings, trained
  offline and run in Gymnasium.
docs_dir: docs
# Only the pages; the results' JSON twins are data (the pages link the plots next to them).
exclude_docs: |
  results/*.json
  hooks/
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences

hooks:
  - docs/hooks/cli_help.py

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            filters: ["!^_"]

nav:
  - Home: index.md
  - Guides:
      - Training: training.md
      - Your own data: datasets.md
      - Real-time control: realtime.md
      - Export and deployment: export.md
      - Distributed training: distributed.md
  - Results:
      - results.md
      - Success vs NFE: results/success_vs_nfe.md
      - Meta-World, ten demos: results/metaworld.md
      - push-T recipe: results/pusht_recipe.md
      - push-T from pixels: results/pusht_pixels.md
      - push-T from pixels, seeds a cell: results/cli_seeds_pusht-pixels.md
      - push-T coupling diagnostics: results/pusht_recipe_couplings.md
      - Toy (paper Table 5): results/toy.md
      - Speed: results/speed.md
      - Speed (quiet rerun): results/speed_quick.md
      - Coupling overhead: results/coupling_overhead.md
      - Quickstart: results/quickstart.md
      - Condition clusters: results/clusters.md
      - Diversity: results/diversity.md
      - push-T expert: results/pusht_expert.md
      - Scripted experts: results/experts.md
      - Datasets (LeRobot AV1 vs Minari): results/datasets.md
      - Real-time control: results/realtime.md
      - Real-time control, push-T pixels: results/realtime_pusht-pixels.md
      - Real-time control, push-T pixels at 50k steps: results/realtime_pusht-pixels-50k.md
      - "Real-time control, push-T pixels at 50k steps: 4 actions a chunk": results/realtime_pusht-pixels-50k-supply4.md
      - "Real-time control, push-T pixels at 50k steps: 8 actions a chunk": results/realtime_pusht-pixels-50k-supply8.md
      - "Real-time control, push-T pixels, three training seeds": results/realtime_pusht-pixels-seeds.md
      - "Real-time control, push-T pixels, three training seeds, 4 actions a chunk": results/realtime_pusht-pixels-seeds-supply4.md
      - "Real-time control, push-T pixels, prefix-trained chunks": results/realtime_pusht-pixels-prefix.md
      - "Real-time control, push-T pixels, prefix-trained chunks, 4 actions a chunk": results/realtime_pusht-pixels-prefix-supply4.md
      - "Real-time control, push-T pixels, prefix-trained chunks, balanced weighting": results/realtime_pusht-pixels-prefix-balanced.md
      - "Real-time control, push-T pixels, prefix-trained chunks, balanced weighting, three seeds": results/realtime_pusht-pixels-prefix-balanced-seeds.md
      - Real-time control, PointMaze: results/realtime_pointmaze-medium.md
      - Real-time control, prefix-trained chunks: results/realtime_prefix.md
      - "Real-time control, prefix loss weighting": results/realtime_prefix_balanced.md
      - "Real-time control, prefix-trained chunks on PointMaze": results/realtime_pointmaze-medium-prefix.md
      - Policy server: results/serving.md
  - Reference:
      - Command line: cli.md
      - Agents: api/agents.md
      - Couplings and conditions: api/couplings.md
      - Samplers: api/sampling.md
      - Policies: api/policies.md
      - Tasks and environments: api/tasks.md
      - Collection and evaluation: api/evaluation.md
      - Policy server: api/serving.md
      - Datasets: api/datasets.md
