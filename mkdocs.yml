site_name: vote-ctrl
site_description: Real-time execution stack for action-chunking VLA robot policies
docs_dir: docs
theme:
  name: material
markdown_extensions:
  - tables
  - toc:
      permalink: true
nav:
  - Home: index.md
  - Commands: commands.md
  - Design: design.md
  - Execution under latency: execution.md
  - Action spaces: action-spaces.md
  - Scenes and training: scenes.md
  - "Datasets: LeRobot v3.0": datasets.md
  - "Scaling evaluation": scaling.md
  - "Hardware: CAN arms": hardware.md
  - "Hardware: WidowX (DYNAMIXEL)": servo-bus.md
  - Remote policies: remote.md
  - Measurements:
      - measurements/index.md
      - Real time: measurements/realtime.md
      - Control-path cost: measurements/pipeline.md
      - Ensembles on a noisy expert: measurements/ensembles.md
      - The shipped policies: measurements/policies.md
      - Decoding speed: measurements/decoding.md
      - CAN bus: measurements/can.md
      - DYNAMIXEL bus: measurements/dxl.md
      - Remote policies: measurements/remote.md
      - Memory over long runs: measurements/memory.md
  - Reference:
      - The VOTE method: vote-method.md
      - CAN protocols: can-protocols.md
      - Remote protocols: remote-protocols.md
  - Development: development.md
