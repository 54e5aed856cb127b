<?xml version="1.0" encoding="UTF-8"?>
<!--
Fast DDS profiles of every fed_wms process (FASTRTPS_DEFAULT_PROFILES_FILE, with
RMW_FASTRTPS_USE_QOS_FROM_XML=1: wms_tools/launch/workspace.py runtime_env sets both).

Why: a reader of a ModelWeights topic must refuse an oversized sample before storing it.
rmw_fastrtps gives every reader a PREALLOCATED_WITH_REALLOC history, which stores a sample
of any size (a flood of 100 MB messages took fed_server to 2.6 GB). A PREALLOCATED history
refuses, in Fast DDS, a sample larger than the type's maximum serialized size from its
first fragment, stores none of it, and acknowledges it so the writer moves on. That needs
a bounded type (msg_defs/msg/ModelWeights.msg). Fast DDS logs each refused sample once
("Change payload size of ... is larger than the history payload size ...", on stdout); the
node never sees it, so it is not in the server's counters.

With RMW_FASTRTPS_USE_QOS_FROM_XML=1 rmw_fastrtps stops forcing its own defaults, so the
default profiles below restate them (rmw_fastrtps 8.4, participant.cpp, publisher.cpp,
subscription.cpp): builtin histories and every other endpoint PREALLOCATED_WITH_REALLOC,
synchronous publication, no data sharing. History, depth, reliability and durability still
come from the ROS QoS (ros_adapters/qos.py). A transport maxMessageSize would not do
this: it limits one datagram, and a writer fragments a sample into datagrams of any size.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="fed_wms_participant" is_default_profile="true">
      <rtps>
        <builtin>
          <readerHistoryMemoryPolicy>PREALLOCATED_WITH_REALLOC</readerHistoryMemoryPolicy>
          <writerHistoryMemoryPolicy>PREALLOCATED_WITH_REALLOC</writerHistoryMemoryPolicy>
        </builtin>
      </rtps>
    </participant>

    <data_writer profile_name="fed_wms_writer" is_default_profile="true">
      <qos>
        <publishMode><kind>SYNCHRONOUS</kind></publishMode>
        <data_sharing><kind>OFF</kind></data_sharing>
      </qos>
      <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    </data_writer>

    <data_reader profile_name="fed_wms_reader" is_default_profile="true">
      <qos>
        <data_sharing><kind>OFF</kind></data_sharing>
      </qos>
      <historyMemoryPolicy>PREALLOCATED_WITH_REALLOC</historyMemoryPolicy>
    </data_reader>

    <!-- rmw_fastrtps picks a reader profile by the ROS topic name: the ModelWeights topics -->
    <data_reader profile_name="/fed/local_weights">
      <qos>
        <data_sharing><kind>OFF</kind></data_sharing>
      </qos>
      <historyMemoryPolicy>PREALLOCATED</historyMemoryPolicy>
    </data_reader>

    <data_reader profile_name="/fed/global_weights">
      <qos>
        <data_sharing><kind>OFF</kind></data_sharing>
      </qos>
      <historyMemoryPolicy>PREALLOCATED</historyMemoryPolicy>
    </data_reader>

    <!-- FedRound is bounded too (msg_defs/msg/FedRound.msg); a WMS's reader keeps 64 -->
    <data_reader profile_name="/fed/round">
      <qos>
        <data_sharing><kind>OFF</kind></data_sharing>
      </qos>
      <historyMemoryPolicy>PREALLOCATED</historyMemoryPolicy>
    </data_reader>
  </profiles>
</dds>
