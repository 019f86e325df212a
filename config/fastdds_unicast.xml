<?xml version="1.0" encoding="UTF-8" ?>
<!-- glyco_guard: discovery without multicast (`--discovery peers:HOST[,HOST...]`).
     Why: many plant networks drop or do not route multicast, so Fast DDS's SPDP multicast
     (239.255.0.1:7400+250*D) never arrives. With an explicit unicast metatraffic locator Fast DDS
     neither listens on nor announces a multicast locator; the peers come from ROS_STATIC_PEERS
     (rmw_fastrtps adds them as initial peers: the unicast discovery ports 7410+250*D+2*id of
     participant ids 0..3 of each host, so at most 4 ROS processes per peer host are reached
     directly; further ones are found when they announce themselves to this host).
     Loaded through FASTRTPS_DEFAULT_PROFILES_FILE, which `glyco-guard run/serve` set. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="glyco_guard_unicast_only" is_default_profile="true">
    <rtps>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator/>
        </metatrafficUnicastLocatorList>
      </builtin>
    </rtps>
  </participant>
</profiles>
